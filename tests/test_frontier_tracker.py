"""FrontierTracker: frontiers recomputed only where the map changed give exactly what a full extraction gives.

The property test draws sequences of map updates (explored disks and rectangles, new obstacles, cells that
become unknown again, a moving agent, bump marks in the traversable map) with a fixed seed (``derandomize``)
and compares every field of every frontier after every update.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from goalvlm.config import FrontierConfig
from goalvlm.frontiers import Frontier, FrontierTracker, extract_frontiers
from goalvlm.planning import traversable_map
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

SHAPE = (48, 56)
CFG = FrontierConfig(min_size_cells=4, fill_pocket_max_cells=6)
POCKETS = {"no pockets filled": FrontierConfig(min_size_cells=4, fill_pocket_max_cells=0), "pockets filled": CFG}


def assert_same(got: list[Frontier], want: list[Frontier]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert (g.frontier_id, g.size, g.centroid, g.waypoint, g.distance_m, g.priority) == (
            w.frontier_id,
            w.size,
            w.centroid,
            w.waypoint,
            w.distance_m,
            w.priority,
        )
        assert np.array_equal(g.cells, w.cells)


def both(
    tracker: FrontierTracker,
    obstacle: np.ndarray,
    explored: np.ndarray,
    agent: tuple[int, int],
    cfg: FrontierConfig = CFG,
    traversable: np.ndarray | None = None,
    **kw,
) -> list[Frontier]:
    got = tracker.extract(obstacle, explored, agent, cfg, traversable, **kw)
    assert_same(got, extract_frontiers(obstacle, explored, agent, cfg, traversable, **kw))
    return got


update = st.tuples(
    st.sampled_from(["reveal_disk", "reveal_rect", "wall", "forget", "hole", "bump"]),
    st.integers(0, SHAPE[0] - 1),
    st.integers(0, SHAPE[1] - 1),
    st.integers(1, 9),
    st.integers(1, 9),
)


@settings(derandomize=True, max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(update, min_size=1, max_size=12), st.sampled_from(sorted(POCKETS)), st.integers(0, 3), st.booleans())
def test_incremental_extraction_equals_the_full_one_after_every_map_update(updates, pockets, radius, keep_unreachable):
    cfg = POCKETS[pockets]
    obstacle = np.zeros(SHAPE, bool)
    explored = np.zeros(SHAPE, bool)
    bumps = np.zeros(SHAPE, bool)
    tracker = FrontierTracker()
    agent = (SHAPE[0] // 2, SHAPE[1] // 2)
    for kind, r, c, a, b in updates:
        canvas = np.zeros(SHAPE, np.uint8)
        if kind == "reveal_disk":
            cv2.circle(canvas, (c, r), a + b, 1, thickness=-1)
            explored |= canvas.astype(bool)
            agent = (r, c)
        elif kind == "reveal_rect":
            explored[r : r + a, c : c + 2 * b] = True
        elif kind == "wall":
            cv2.line(canvas, (c, r), (min(c + 3 * b, SHAPE[1] - 1), min(r + a, SHAPE[0] - 1)), 1)
            obstacle |= canvas.astype(bool)
            explored |= obstacle
        elif kind == "forget":  # a fused map can lose cells: a teammate's map dropped, a resync
            explored[r : r + a, c : c + b] = False
            obstacle[r : r + a, c : c + b] = False
        elif kind == "hole":  # at most 3 x 2 cells: a pocket to fill, or not
            explored[r : r + 1 + a % 3, c : c + 1 + b % 2] = False
        else:
            bumps[r, c] = True
        trav = traversable_map(obstacle, None, 0.05, 0.05, bumps)
        both(
            tracker,
            obstacle,
            explored,
            agent,
            cfg,
            trav,
            waypoint_radius_cells=radius,
            keep_unreachable=keep_unreachable,
            max_candidates=0,
        )
        both(tracker, obstacle, explored, agent, cfg, trav, waypoint_radius_cells=radius, max_candidates=2)


def open_room() -> tuple[np.ndarray, np.ndarray]:
    """A 40 x 80 map explored on its top half: one long frontier along row 19."""
    obstacle = np.zeros((40, 80), bool)
    explored = np.zeros((40, 80), bool)
    explored[:20, :] = True
    return obstacle, explored


def test_a_region_cut_in_two_far_from_its_ends_comes_out_as_two_whole_regions():
    obstacle, explored = open_room()
    tracker = FrontierTracker()
    assert [f.size for f in both(tracker, obstacle, explored, (5, 40), max_candidates=0)] == [80]
    obstacle[10:21, 39:41] = True  # a wall across the frontier: the window of this change is 2 cells wide
    explored[10:21, 39:41] = True
    found = both(tracker, obstacle, explored, (5, 20), max_candidates=0)
    assert sorted(f.size for f in found) == [39, 39]
    assert {int(f.cells[:, 1].min()) for f in found} == {0, 41}


def test_two_regions_joined_by_a_change_become_one():
    obstacle, explored = open_room()
    obstacle[:20, 40] = True
    tracker = FrontierTracker()
    assert len(both(tracker, obstacle, explored, (5, 20), max_candidates=0)) == 2
    obstacle[:20, 40] = False
    assert [f.size for f in both(tracker, obstacle, explored, (5, 20), max_candidates=0)] == [80]


def test_an_unknown_strip_cut_off_into_a_pocket_is_filled_far_from_the_changed_cells():
    obstacle, explored = open_room()
    explored[:, :] = True
    explored[5:7, 12:42] = False  # a 2 x 30 unknown strip, open to the unknown column below its right end
    explored[7:40, 40:42] = False
    cfg = FrontierConfig(min_size_cells=4, fill_pocket_max_cells=60)
    tracker = FrontierTracker()
    before = both(tracker, obstacle, explored, (20, 5), cfg, max_candidates=0)
    assert any(int(f.cells[:, 1].min()) < 14 for f in before)  # the strip's far end is a frontier
    explored[7:9, 40:42] = True  # a 2 x 2 change cuts the strip off: 60 cells, a pocket
    after = both(tracker, obstacle, explored, (20, 5), cfg, max_candidates=0)
    assert after and all(int(f.cells[:, 0].min()) >= 8 for f in after)  # only the column is left


def test_a_frontier_cell_made_at_the_edge_of_a_change_joins_the_region_beside_it():
    obstacle = np.zeros((20, 20), bool)
    explored = np.ones((20, 20), bool)
    explored[8:12, 13] = False  # a 4-cell unknown slit: a 10-cell frontier ring, two cells from column 10
    cfg = FrontierConfig(min_size_cells=1, fill_pocket_max_cells=0)
    tracker = FrontierTracker()
    assert [f.size for f in both(tracker, obstacle, explored, (2, 2), cfg, max_candidates=0)] == [10]
    explored[10, 10] = False  # its 4 neighbours become frontier cells, (10, 11) beside the ring's (10, 12)
    assert [f.size for f in both(tracker, obstacle, explored, (2, 2), cfg, max_candidates=0)] == [14]


def test_a_pocket_half_inside_the_reach_of_a_change_stays_filled():
    obstacle = np.zeros((40, 80), bool)
    explored = np.ones((40, 80), bool)
    explored[10, 31:37] = False  # a 6-cell pocket in a row: filled
    cfg = FrontierConfig(min_size_cells=1, fill_pocket_max_cells=6)
    tracker = FrontierTracker()
    assert both(tracker, obstacle, explored, (30, 5), cfg, max_candidates=0) == []
    obstacle[10, 25] = True  # reaches 6 cells, to column 31: the rest of the pocket lies beyond
    assert both(tracker, obstacle, explored, (30, 5), cfg, max_candidates=0) == []


def test_an_unchanged_map_reuses_its_regions_and_reads_the_traversable_map_afresh():
    obstacle, explored = open_room()
    tracker = FrontierTracker()
    first = both(tracker, obstacle, explored, (5, 40), max_candidates=0)
    blocked = np.zeros((40, 80), bool)  # nothing traversable: every waypoint is unreachable now
    again = both(tracker, obstacle, explored, (5, 40), traversable=blocked, max_candidates=0, keep_unreachable=True)
    assert first[0].cells is again[0].cells  # the same region, not relabelled
    assert not again[0].reachable and first[0].reachable


def test_a_tracker_starts_over_on_another_map_shape_or_pocket_size():
    tracker = FrontierTracker()
    obstacle, explored = open_room()
    both(tracker, obstacle, explored, (5, 40), max_candidates=0)
    both(tracker, obstacle[:30, :50], explored[:30, :50], (5, 20), max_candidates=0)
    both(
        tracker,
        obstacle[:30, :50],
        explored[:30, :50],
        (5, 20),
        FrontierConfig(fill_pocket_max_cells=0),
        max_candidates=0,
    )


def test_regions_sharing_a_waypoint_are_ordered_by_their_first_cell_in_both_extractions():
    # two 3-cell regions mirrored about the one traversable cell: same size, same waypoint, same distance
    obstacle = np.ones((9, 9), bool)
    explored = np.ones((9, 9), bool)
    obstacle[4, 1:8] = False
    explored[3, 1:4] = False
    explored[3, 5:8] = False
    trav = np.zeros((9, 9), bool)
    trav[4, 4] = True
    cfg = FrontierConfig(min_size_cells=3, fill_pocket_max_cells=0)
    found = both(FrontierTracker(), obstacle, explored, (4, 4), cfg, trav, waypoint_radius_cells=4, max_candidates=0)
    assert len(found) == 2 and found[0].waypoint == found[1].waypoint
    assert tuple(found[0].cells[0]) < tuple(found[1].cells[0])


def test_frontier_cells_from_a_tracker_cannot_be_written():
    obstacle, explored = open_room()
    found = FrontierTracker().extract(obstacle, explored, (5, 40), CFG)
    with pytest.raises(ValueError):
        found[0].cells[0, 0] = 0


def test_a_tracker_refuses_bad_input_like_extract_frontiers():
    obstacle, explored = open_room()
    with pytest.raises(ValueError, match="max_candidates"):
        FrontierTracker().extract(obstacle, explored, (5, 40), CFG, max_candidates=-1)
    with pytest.raises(ValueError, match="resolution"):
        FrontierTracker().extract(obstacle, explored, (5, 40), CFG, resolution_m=0.0)
