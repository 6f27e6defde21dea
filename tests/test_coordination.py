import itertools

import numpy as np
import pytest
from goalvlm.coordination import (
    allocate,
    allocate_greedy,
    allocate_independent,
    allocate_optimal,
    fuse_maps,
)


def test_fuse_maps_is_elementwise_max():
    rng = np.random.default_rng(0)
    maps = [rng.random((3, 8, 8)).astype(np.float32) for _ in range(3)]
    fused = fuse_maps(maps)
    np.testing.assert_array_equal(fused, np.maximum(np.maximum(maps[0], maps[1]), maps[2]))
    assert fused.dtype == np.float32
    assert fused is not maps[0] and not np.shares_memory(fused, maps[0])
    before = maps[0].copy()
    fuse_maps(maps)
    np.testing.assert_array_equal(maps[0], before)  # inputs untouched
    a = np.zeros((2, 2), bool)
    b = np.array([[True, False], [False, False]])
    np.testing.assert_array_equal(fuse_maps([a, b]), b)


def test_fuse_maps_bad_input():
    with pytest.raises(ValueError):
        fuse_maps([])
    with pytest.raises(ValueError, match="shape"):
        fuse_maps([np.zeros((3, 4, 4)), np.zeros((3, 4, 5))])


def test_two_agents_with_the_same_preference_get_different_frontiers():
    u = np.array([[0.9, 0.5, 0.1], [0.9, 0.5, 0.1]])
    assert allocate_greedy(u) == [0, 1]


def test_order_is_respected():
    # agent 1 values frontier 0 more, but agent 0 chooses first
    u = np.array([[0.6, 0.5], [0.9, 0.1]])
    assert allocate_greedy(u) == [0, 1]
    assert allocate_greedy(u, order=[1, 0]) == [1, 0]
    with pytest.raises(ValueError):
        allocate_greedy(u, order=[0, 0])


def test_neighbours_of_a_taken_frontier_are_removed():
    cells = np.array([[0, 0], [0, 10], [0, 100]])
    u = np.array([[0.9, 0.8, 0.1], [0.9, 0.8, 0.1]])
    assert allocate_greedy(u) == [0, 1]  # no radius: agent 1 takes the runner-up next door
    assert allocate_greedy(u, cells, neighbour_radius_cells=20) == [0, 2]  # it is removed with frontier 0
    assert allocate("greedy", u, cells, 20) == [0, 2]


def test_one_frontier_both_agents_get_a_target():
    u = np.array([[0.3], [0.7]])
    assert allocate_greedy(u) == [0, 0]
    assert allocate_optimal(u) == [0, 0]
    assert allocate_independent(u) == [0, 0]


def test_spare_agents_take_their_own_best():
    u = np.array([[0.9, 0.2], [0.8, 0.3], [0.1, 0.7], [0.6, 0.5]])
    result = allocate_greedy(u)
    assert result[:2] == [0, 1]
    assert result[2] == 1 and result[3] == 0  # no frontier left: each spare agent takes its own best


def test_neighbour_removal_never_doubles_up_when_frontiers_remain():
    # all frontiers are neighbours: after agent 0, nothing is "available", yet two frontiers are free
    cells = np.array([[0, 0], [0, 3], [0, 6]])
    u = np.array([[0.9, 0.5, 0.4], [0.9, 0.2, 0.6], [0.9, 0.8, 0.1]])
    result = allocate_greedy(u, cells, neighbour_radius_cells=50)
    assert result == [0, 2, 1]
    assert len(set(result)) == 3


def test_greedy_never_assigns_one_frontier_twice_when_there_are_enough():
    rng = np.random.default_rng(1)
    for _ in range(200):
        n_agents = int(rng.integers(1, 6))
        n_frontiers = int(rng.integers(n_agents, 9))
        u = rng.random((n_agents, n_frontiers))
        cells = rng.integers(0, 60, size=(n_frontiers, 2))
        result = allocate_greedy(u, cells, neighbour_radius_cells=float(rng.integers(0, 30)))
        assert len(set(result)) == n_agents
        assert all(0 <= f < n_frontiers for f in result)
        optimal = allocate_optimal(u)
        assert len(set(optimal)) == n_agents


def test_optimal_maximises_total_utility():
    u = np.array([[10.0, 9.0], [8.0, 1.0]])
    assert allocate_greedy(u) == [0, 1]  # 11
    assert allocate_optimal(u) == [1, 0]  # 17
    rng = np.random.default_rng(2)
    for _ in range(30):
        u = rng.random((3, 4))
        best = max(sum(u[a, f] for a, f in enumerate(p)) for p in itertools.permutations(range(4), 3))
        got = allocate_optimal(u)
        assert sum(u[a, f] for a, f in enumerate(got)) == pytest.approx(best)
        greedy = allocate_greedy(u)
        assert sum(u[a, f] for a, f in enumerate(greedy)) <= best + 1e-12


def test_optimal_handles_minus_inf_and_spares():
    u = np.array([[-np.inf, 1.0], [0.5, -np.inf], [0.2, 0.9]])
    result = allocate_optimal(u)
    assert result[0] == 1 and result[1] == 0
    assert result[2] == 1  # spare agent: its own best


def test_no_frontiers_and_bad_input():
    assert allocate_greedy(np.zeros((2, 0))) == [-1, -1]
    assert allocate_optimal(np.zeros((2, 0))) == [-1, -1]
    with pytest.raises(ValueError, match="NaN"):
        allocate_greedy(np.array([[np.nan, 1.0]]))
    with pytest.raises(ValueError):
        allocate_greedy(np.zeros(3))
    with pytest.raises(ValueError):
        allocate_greedy(np.zeros((2, 3)), np.zeros((2, 2)), neighbour_radius_cells=5)
    with pytest.raises(ValueError, match="unknown allocation"):
        allocate("auction", np.zeros((1, 1)))

