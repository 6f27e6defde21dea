import itertools

import numpy as np
import pytest
from goalvlm.tour import MAX_TOUR_FRONTIERS, between_bound_m, between_geodesic_m, first_leg_latencies


def brute_force(start, between, weights):
    """Every order of every frontier, walked leg by leg: the least expected latency per first frontier."""
    w = weights / weights.sum()
    best = np.full(len(start), np.inf)
    for order in itertools.permutations(range(len(start))):
        walked = start[order[0]]
        latency = w[order[0]] * walked
        for a, b in itertools.pairwise(order):
            walked += between[a, b]
            latency += w[b] * walked
        best[order[0]] = min(best[order[0]], latency)
    return best


def line(xs):
    """Frontiers on a straight corridor through the agent at 0."""
    p = np.array([[x, 0.0] for x in xs])
    return np.abs(p[:, 0]), np.abs(p[:, None, 0] - p[None, :, 0])


@pytest.mark.parametrize("n", [1, 2, 4, 6])
def test_the_dynamic_programme_finds_the_best_tour_of_every_order(n):
    rng = np.random.default_rng(n)
    for _ in range(5):
        points = rng.random((n, 2)) * 8.0
        start = np.hypot(points[:, 0] - 4.0, points[:, 1] - 4.0) + rng.random(n)
        between = between_bound_m(points, start)
        weights = rng.random(n) + 0.01
        np.testing.assert_allclose(first_leg_latencies(start, between, weights), brute_force(start, between, weights))


def test_with_equal_weights_a_near_cluster_goes_before_a_lone_nearer_frontier():
    # one frontier 1 m right, three 1.2-1.4 m left: the nearest first walks back past the agent for the three
    start, between = line([1.0, -1.2, -1.3, -1.4])
    latency = first_leg_latencies(start, between, np.ones(4))
    assert int(np.argmin(start)) == 0
    assert int(np.argmin(latency)) == 1  # the nearest of the cluster
    np.testing.assert_allclose(latency[1], (1.2 + 1.3 + 1.4 + 3.8) / 4)
    np.testing.assert_allclose(latency[0], (1.0 + 3.2 + 3.3 + 3.4) / 4)


def test_a_likely_frontier_is_worth_a_detour_only_when_it_is_likely_enough():
    start, between = line([0.5, -4.0])
    assert int(np.argmin(first_leg_latencies(start, between, np.array([0.5, 0.5])))) == 0
    # the near one first delays the far one by 1 m (there and back), the far one first delays the near one
    # by 8 m: the near one goes first while w_far * 1 < w_near * 8, i.e. w_near > 1/9
    assert int(np.argmin(first_leg_latencies(start, between, np.array([0.12, 0.88])))) == 0
    assert int(np.argmin(first_leg_latencies(start, between, np.array([0.1, 0.9])))) == 1


def test_the_between_bound_is_the_straight_line_or_the_difference_of_paths_from_the_agent():
    points = np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 1.0]])
    start = np.array([1.0, 5.0, 9.0])  # the third is down a long corridor although it is near in a line
    bound = between_bound_m(points, start)
    assert bound.shape == (3, 3) and np.allclose(bound, bound.T) and np.allclose(np.diag(bound), 0.0)
    assert bound[0, 1] == pytest.approx(5.0)  # the straight line
    assert bound[0, 2] == pytest.approx(8.0)  # at least 9 - 1 by the triangle inequality


def test_bad_tours_are_refused_with_a_reason():
    start, between = line([1.0, 2.0])
    with pytest.raises(ValueError, match="non-empty"):
        first_leg_latencies(np.zeros(0), np.zeros((0, 0)), np.zeros(0))
    with pytest.raises(ValueError, match="must be"):
        first_leg_latencies(start, between[:1], np.ones(2))
    with pytest.raises(ValueError, match="finite"):
        first_leg_latencies(np.array([1.0, np.inf]), between, np.ones(2))
    with pytest.raises(ValueError, match=">= 0"):
        first_leg_latencies(start, between, np.zeros(2))
    with pytest.raises(ValueError, match="too large"):
        n = MAX_TOUR_FRONTIERS + 1
        first_leg_latencies(np.ones(n), np.ones((n, n)), np.ones(n))


def test_geodesic_paths_between_frontiers_go_round_a_wall_that_the_bound_sees_through():
    traversable = np.ones((200, 200), bool)
    traversable[96:105, :180] = False  # an inflated wall, open at its right end
    waypoints = np.array([[90, 20], [110, 20], [90, 60]])
    marched = between_geodesic_m(traversable, waypoints, 0.05, window=(0, 200, 0, 200))
    assert np.allclose(marched, marched.T) and np.allclose(np.diag(marched), 0.0)
    assert marched[0, 2] == pytest.approx(2.0, abs=0.1)  # same side: the straight line
    # either side of the wall: round its end at column 180, about 2 x 8 m
    assert 15.5 < marched[0, 1] < 17.5
    assert between_bound_m(waypoints * 0.05, np.zeros(3))[0, 1] == pytest.approx(1.0)
    # a window that cuts the way round leaves them unconnected
    assert np.isinf(between_geodesic_m(traversable, waypoints, 0.05, window=(80, 120, 0, 100))[0, 1])
    with pytest.raises(ValueError):
        between_geodesic_m(traversable, waypoints[:, :1], 0.05)
