import math

import numpy as np
import pytest
from goalvlm.agent import NavigationAgent
from goalvlm.config import FrontierConfig, GoalVLMConfig
from goalvlm.frontiers import (
    Frontier,
    extract_frontiers,
    fill_small_pockets,
    keep_candidates,
    nearest_frontier,
    random_frontier,
)
from goalvlm.mapping import EXPLORED, NUM_BASE_CHANNELS, OBSTACLE
from goalvlm.perception import ReasonRequest, ReasonResult
from goalvlm.planning import geodesic_distance, traversable_map

CFG = FrontierConfig()  # K = 4, min size 10, pockets up to 20 cells filled


def room_map() -> tuple[np.ndarray, np.ndarray]:
    """A 30 x 40 map: one explored room, open on its right side, with a door, a narrow gap and two pockets."""
    obstacle = np.zeros((30, 40), bool)
    explored = np.zeros((30, 40), bool)
    explored[5:25, 5:30] = True
    obstacle[5, 5:30] = True  # top wall
    obstacle[24, 5:30] = True  # bottom wall
    obstacle[5:25, 5] = True  # left wall
    obstacle[5, 10:22] = False  # a 12-cell door in the top wall
    obstacle[14:18, 5] = False  # a 4-cell gap in the left wall: below the minimum size
    explored[14:17, 20:23] = False  # a 3 x 3 unknown pocket: filled, not a frontier
    explored[16:22, 10:16] = False  # a 6 x 6 unknown pocket: bigger than the fill size, a real frontier
    return obstacle, explored


def cell_set(frontier: Frontier) -> frozenset:
    return frozenset(map(tuple, frontier.cells.tolist()))


def test_hand_drawn_room_gives_exactly_the_expected_regions():
    obstacle, explored = room_map()
    found = extract_frontiers(obstacle, explored, (12, 25), CFG, max_candidates=0)
    open_side = frozenset((r, 29) for r in range(6, 24))
    door = frozenset((5, c) for c in range(10, 22))
    ring = frozenset(
        [(15, c) for c in range(10, 16)] + [(22, c) for c in range(10, 16)]
        + [(r, 9) for r in range(16, 22)] + [(r, 16) for r in range(16, 22)]
    )
    assert {cell_set(f) for f in found} == {open_side, door, ring}
    for f in found:
        assert f.size == len(f.cells)
        assert f.reachable


def test_small_pockets_are_filled_and_small_regions_dropped_only_by_the_rules():
    obstacle, explored = room_map()
    no_fill = FrontierConfig(fill_pocket_max_cells=0)
    found = extract_frontiers(obstacle, explored, (12, 25), no_fill, max_candidates=0)
    pocket_ring = frozenset(
        [(13, c) for c in range(20, 23)] + [(17, c) for c in range(20, 23)]
        + [(r, 19) for r in range(14, 17)] + [(r, 23) for r in range(14, 17)]
    )
    assert pocket_ring in {cell_set(f) for f in found}
    tiny = FrontierConfig(min_size_cells=3)
    found = extract_frontiers(obstacle, explored, (12, 25), tiny, max_candidates=0)
    assert frozenset((r, 6) for r in range(14, 18)) not in {cell_set(f) for f in found}  # gap cells are col 5
    assert frozenset((r, 5) for r in range(14, 18)) in {cell_set(f) for f in found}

    filled = fill_small_pockets(explored, 20)
    assert filled[14:17, 20:23].all() and not filled[16:22, 10:16].any()
    assert not filled[0, 0]  # the big unknown outside is not a pocket


def test_waypoint_is_reachable_free_cell_not_the_raw_centroid():
    obstacle, explored = room_map()
    trav = traversable_map(obstacle, None, 0.17, 0.05)
    found = extract_frontiers(obstacle, explored, (12, 25), CFG, traversable=trav, max_candidates=0)
    assert len(found) == 3
    ring = max(found, key=lambda f: f.size)
    # the ring's centroid is the middle of the unknown pocket
    assert ring.centroid == pytest.approx((18.5, 12.5))
    assert not explored[round(ring.centroid[0]), round(ring.centroid[1])]
    for f in found:
        wr, wc = f.waypoint
        assert explored[wr, wc] and not obstacle[wr, wc] and trav[wr, wc]
        assert min(math.dist(f.waypoint, cell) for cell in f.cells.tolist()) <= 10
    # a wide agent (0.30 m = 6 cells): every door cell lies inside the inflated wall, so the waypoint is a
    # traversable cell inside the room below the door
    wide = traversable_map(obstacle, None, 0.30, 0.05)
    found = extract_frontiers(obstacle, explored, (12, 25), CFG, traversable=wide, max_candidates=0)
    door = next(f for f in found if f.cells[:, 0].max() == 5)
    assert not wide[door.cells[:, 0], door.cells[:, 1]].any()
    assert wide[door.waypoint] and door.waypoint[0] > 5
    assert door.reachable


def test_distances_are_geodesic_from_the_agent():
    obstacle, explored = room_map()
    agent = (12, 25)
    found = extract_frontiers(obstacle, explored, agent, CFG, max_candidates=0, resolution_m=0.05)
    source = np.zeros_like(obstacle)
    source[agent] = True
    field = geodesic_distance(~obstacle, source)
    for f in found:
        assert f.distance_m == pytest.approx(field[f.waypoint] * 0.05)
        assert f.priority == pytest.approx(f.size / (1.0 + f.distance_m))
    given = extract_frontiers(obstacle, explored, agent, CFG, distance_field=field, max_candidates=0)
    assert [f.distance_m for f in given] == [f.distance_m for f in found]


def test_a_block_marched_distance_field_keeps_the_regions_and_their_distances_within_a_block():
    obstacle, explored = room_map()
    obstacle[5:25, 17] = True  # a wall through the room ...
    obstacle[20, 17] = False  # ... with a one-cell gap, which blocks of 2 must keep open
    agent = (12, 25)
    exact = extract_frontiers(obstacle, explored, agent, CFG, max_candidates=0)
    coarse_cfg = CFG.model_copy(update={"distance_field_block_cells": 2})
    coarse = extract_frontiers(obstacle, explored, agent, coarse_cfg, max_candidates=0)
    assert set(map(cell_set, coarse)) == set(map(cell_set, exact))
    by_cells = {cell_set(f): f for f in exact}
    behind_the_wall = 0
    for f in coarse:
        e = by_cells[cell_set(f)]
        assert f.reachable and e.reachable
        assert f.waypoint == e.waypoint or math.dist(f.waypoint, e.waypoint) <= 2
        # within a block's diagonal of the exact path, per side of the path, and never shorter than a straight line
        assert abs(f.distance_m - e.distance_m) <= 2 * math.sqrt(2) * 2 * 0.05 + 1e-9
        assert f.distance_m >= math.dist(agent, f.waypoint) * 0.05 - 2 * math.sqrt(2) * 0.05
        behind_the_wall += f.waypoint[1] < 17
    assert behind_the_wall  # reached through the one-cell gap
    with pytest.raises(ValueError):
        FrontierConfig(distance_field_block_cells=0)


def blocks_map() -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """All explored and free except square unknown blocks: one small block near the agent, five big far ones."""
    obstacle = np.zeros((200, 200), bool)
    explored = np.ones((200, 200), bool)
    agent = (100, 100)
    explored[110:116, 100:106] = False  # near, 6 x 6: ring of 24 cells at ~0.5 m
    for r, c in [(5, 5), (5, 85), (5, 165), (165, 5), (165, 165)]:
        explored[r : r + 30, c : c + 30] = False  # far, 30 x 30: ring of 120 cells at 3-5 m
    return obstacle, explored, agent


def test_k_candidates_keep_the_nearest_and_rank_by_priority():
    obstacle, explored, agent = blocks_map()
    everything = extract_frontiers(obstacle, explored, agent, CFG, max_candidates=0)
    assert len(everything) == 6
    near = min(everything, key=lambda f: f.distance_m)
    assert near.size == 24
    assert near.priority < min(f.priority for f in everything if f is not near)  # lowest priority of all

    kept = extract_frontiers(obstacle, explored, agent, CFG)
    assert len(kept) == CFG.max_candidates
    assert [f.frontier_id for f in kept] == list(range(4))
    priorities = [f.priority for f in kept]
    assert priorities == sorted(priorities, reverse=True)
    assert any(f.size == 24 for f in kept)  # the nearest survives the cut
    big = sorted((f for f in everything if f.size == 120), key=lambda f: -f.priority)
    assert {f.waypoint for f in kept if f.size == 120} == {f.waypoint for f in big[:3]}


def test_nearest_frontier_is_the_closest_not_the_farthest():
    def fake(i: int, distance_m: float, size: int = 20) -> Frontier:
        return Frontier(i, np.zeros((size, 2), np.int64), size, (0.0, 0.0), (0, 0), distance_m, size / (1 + distance_m))

    frontiers = [fake(0, 5.0), fake(1, 1.0), fake(2, 3.0), fake(3, math.inf)]
    assert nearest_frontier(frontiers).frontier_id == 1
    assert nearest_frontier([fake(0, 2.0, 10), fake(1, 2.0, 30)]).frontier_id == 1  # tie: the larger
    assert nearest_frontier([fake(0, math.inf)]) is None
    assert nearest_frontier([]) is None

    obstacle, explored, agent = blocks_map()
    kept = extract_frontiers(obstacle, explored, agent, CFG)
    assert kept[0].size == 120  # the top of the ranking is a far one ...
    assert nearest_frontier(kept).size == 24  # ... but the nearest is the small one next to the agent
    assert nearest_frontier(kept).distance_m == min(f.distance_m for f in kept)


def test_random_frontier_is_seeded_and_reachable_only():
    obstacle, explored, agent = blocks_map()
    kept = extract_frontiers(obstacle, explored, agent, CFG)
    a = [random_frontier(kept, np.random.default_rng(7)).frontier_id for _ in range(3)]
    b = [random_frontier(kept, np.random.default_rng(7)).frontier_id for _ in range(3)]
    assert a == b
    picks = {random_frontier(kept, np.random.default_rng(s)).frontier_id for s in range(40)}
    assert picks == set(range(4))
    assert random_frontier([], np.random.default_rng(0)) is None


def test_unreachable_regions_are_dropped_or_reported_inf():
    obstacle = np.zeros((60, 60), bool)
    explored = np.zeros((60, 60), bool)
    explored[5:25, 5:25] = True  # the agent's area, open on the right (col 24 frontier)
    obstacle[5, 5:25] = obstacle[24, 5:25] = obstacle[5:25, 5] = True
    explored[35:55, 30:50] = True  # a walled area open only at its bottom, towards unknown space
    obstacle[35, 30:50] = obstacle[35:55, 30] = obstacle[35:55, 49] = True
    trav = explored & ~obstacle  # pessimistic: unknown space is not traversable here
    found = extract_frontiers(obstacle, explored, (15, 15), CFG, traversable=trav, max_candidates=0)
    assert [cell_set(f) for f in found] == [frozenset((r, 24) for r in range(6, 24))]
    both = extract_frontiers(
        obstacle, explored, (15, 15), CFG, traversable=trav, max_candidates=0, keep_unreachable=True
    )
    lost = [f for f in both if not f.reachable]
    assert len(both) == 2 and len(lost) == 1
    assert cell_set(lost[0]) == frozenset((54, c) for c in range(31, 49))
    assert math.isinf(lost[0].distance_m) and lost[0].priority == 0.0
    assert nearest_frontier(both).reachable


def test_nothing_explored_and_bad_input():
    obstacle = np.zeros((20, 20), bool)
    assert extract_frontiers(obstacle, np.zeros((20, 20), bool), (3, 3), CFG) == []
    assert extract_frontiers(obstacle, np.ones((20, 20), bool), (3, 3), CFG) == []  # all known: no frontier
    with pytest.raises(ValueError, match="shape"):
        extract_frontiers(obstacle, np.ones((10, 20), bool), (3, 3), CFG)
    with pytest.raises(ValueError, match="outside"):
        extract_frontiers(obstacle, np.ones((20, 20), bool), (30, 3), CFG)
    with pytest.raises(ValueError):
        extract_frontiers(obstacle, np.ones((20, 20), bool), (3, 3), CFG, max_candidates=-1)


def test_dropping_frontiers_before_the_cut_keeps_the_nearest_among_the_candidates():
    obstacle, explored, agent = blocks_map()
    everything = extract_frontiers(obstacle, explored, agent, CFG, max_candidates=0)
    near = min(everything, key=lambda f: f.distance_m)
    # a blacklist drops the top-ranked frontier: slicing the rest to K would lose the (lowest-ranked) nearest
    rest = everything[1:]
    assert near not in rest[: CFG.max_candidates]
    kept = keep_candidates(rest, CFG.max_candidates)
    assert len(kept) == CFG.max_candidates
    assert near in kept and kept[: CFG.max_candidates - 1] == rest[: CFG.max_candidates - 1]
    assert keep_candidates(rest, 0) == rest and keep_candidates(rest[:2], 4) == rest[:2]
    with pytest.raises(ValueError):
        keep_candidates(rest, -1)


def blocks_agent(policy: str, keep_nearest: bool = False) -> tuple[NavigationAgent, np.ndarray]:
    obstacle, explored, agent = blocks_map()
    cfg = GoalVLMConfig()
    cfg.mapping.map_size_cells = 200
    cfg.policy.name = policy
    cfg.frontiers.keep_nearest_candidate = keep_nearest
    nav = NavigationAgent(cfg)
    x, y = nav.frame.cell_to_world(*agent)
    nav.localise((float(x), float(y), 0.0))
    fused = np.zeros((NUM_BASE_CHANNELS, 200, 200), np.float32)
    fused[OBSTACLE], fused[EXPLORED] = obstacle, explored
    return nav, fused


def test_nearest_frontier_policy_chooses_among_every_frontier_and_skips_the_blacklisted():
    nav, fused = blocks_agent("nearest-frontier")
    first = nav.propose(fused)
    assert len(first.frontiers) == 6  # no K cut: the small near one ranks last by priority
    assert first.frontiers[int(np.argmax(first.utilities))].size == 24
    best_ranked = first.frontiers[0]
    assert best_ranked.size == 120
    nav.explore.blacklist.append(best_ranked.waypoint)
    again = nav.propose(fused)
    assert len(again.frontiers) == 5
    assert all(f.waypoint != best_ranked.waypoint for f in again.frontiers)
    assert again.frontiers[int(np.argmax(again.utilities))].size == 24


@pytest.mark.parametrize("keep_nearest", [False, True])
def test_goalvlm_offers_k_candidates_cut_after_the_blacklist(keep_nearest):
    nav, fused = blocks_agent("goalvlm", keep_nearest)
    nav.explore.blacklist.append(nav.propose(fused).frontiers[0].waypoint)
    offered = nav.propose(fused).frontiers
    assert len(offered) == nav.cfg.frontiers.max_candidates
    assert all(f.size == 120 for f in offered[:-1])
    assert (offered[-1].size == 24) == keep_nearest  # the small nearest one only where asked for


class FavourOneFrontier:
    """A reasoner that scores the farthest candidate `ratio` times every other one (a rule, not a model)."""

    name = "favour-one"

    def __init__(self, ratio: float) -> None:
        self.ratio = ratio
        self.favoured: int | None = None

    def reason(self, request: ReasonRequest) -> ReasonResult:
        favoured = max(request.frontiers, key=lambda f: f.distance_m)
        self.favoured = favoured.frontier_id
        raw = {f.frontier_id: (self.ratio if f is favoured else 1.0) for f in request.frontiers}
        total = sum(raw.values())
        return ReasonResult("", "unknown", {}, 0.5, {i: v / total for i, v in raw.items()}, self.name)


def test_a_mild_reasoner_preference_for_a_far_frontier_does_not_pay_for_the_walk():
    nav, fused = blocks_agent("goalvlm")
    nav.reasoner = FavourOneFrontier(2.0)
    nav.state.goal_text = "refrigerator"
    priced = nav.propose(fused)
    assert all(f.size == 120 for f in priced.frontiers)  # the K by priority: the small near one is not offered
    nearest = min(f.distance_m for f in priced.frontiers)
    assert priced.frontiers[int(np.argmax(priced.utilities))].distance_m == nearest
    assert nav.reasoner.favoured != priced.frontiers[int(np.argmax(priced.utilities))].frontier_id

