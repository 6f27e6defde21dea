"""Frontier regions of an explored BEV map, and the two baseline frontier choices (nearest, random).

A frontier cell is a known-free cell (explored, not an obstacle) 4-adjacent to an unknown cell. Small
unknown pockets inside the explored area (sensor holes, the footprint of furniture seen from above) are
filled first so they do not become frontiers. Frontier cells are grouped into 8-connected regions; regions
smaller than ``min_size_cells`` are dropped.

Each region gets a *waypoint*: the reachable known-free cell nearest (Euclidean) to its centroid within
``waypoint_radius_cells`` of the region. The centroid itself is often in an obstacle or in unknown space
(e.g. the centroid of an L-shaped frontier), so it is never used as a goal.

Which K candidates are kept (``FrontierConfig.max_candidates``): the **nearest** reachable region by path
distance is always kept (so the nearest-frontier fallback is always available); the remaining slots go
to the regions with the highest ``priority = size_cells / (1 + distance_m)`` -- large and close first.
The returned list is sorted by priority, highest first; ``frontier_id`` is the index in that list.
Unreachable regions are dropped unless asked for.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

from goalvlm.config import FrontierConfig
from goalvlm.planning import _check_cell, _check_grid, _clip_window, block_any, disk_kernel, geodesic_distance

_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


@dataclass(frozen=True, eq=False)
class Frontier:
    frontier_id: int
    cells: np.ndarray  # (n, 2) int64 (row, col) of the frontier cells
    size: int
    centroid: tuple[float, float]  # (row, col), may lie in an obstacle or unknown space
    waypoint: tuple[int, int]  # reachable known-free cell near the region: plan to this
    distance_m: float  # geodesic agent -> waypoint; inf when unreachable
    priority: float  # size / (1 + distance_m), the ranking of the K candidates

    @property
    def reachable(self) -> bool:
        return math.isfinite(self.distance_m)


def fill_small_pockets(explored: np.ndarray, max_cells: int) -> np.ndarray:
    """``explored`` with every 4-connected unknown region of at most ``max_cells`` cells marked explored."""
    explored = _check_grid("explored", explored)
    if max_cells <= 0:
        return explored.copy()
    unknown = (~explored).view(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(unknown, connectivity=4)
    small = np.zeros(n, bool)
    small[1:] = stats[1:, cv2.CC_STAT_AREA] <= max_cells
    if not small.any():
        return explored.copy()
    return explored | small[labels]


def frontier_mask(obstacle: np.ndarray, explored: np.ndarray, fill_pocket_max_cells: int = 0) -> np.ndarray:
    """Known-free cells 4-adjacent to unknown cells (after filling small unknown pockets)."""
    obstacle = _check_grid("obstacle", obstacle)
    explored = _check_grid("explored", explored, obstacle.shape)
    unknown = ~fill_small_pockets(explored, fill_pocket_max_cells)
    free = explored & ~obstacle
    near_unknown = cv2.dilate(unknown.view(np.uint8), _CROSS, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    return free & near_unknown


def extract_frontiers(
    obstacle: np.ndarray,
    explored: np.ndarray,
    agent_cell: tuple[int, int],
    cfg: FrontierConfig,
    traversable: np.ndarray | None = None,
    distance_field: np.ndarray | None = None,
    resolution_m: float = 0.05,
    *,
    max_candidates: int | None = None,
    waypoint_radius_cells: int = 10,
    keep_unreachable: bool = False,
) -> list[Frontier]:
    """Frontier regions of the map, at most ``max_candidates`` (default ``cfg.max_candidates``; 0 = all).

    ``traversable`` is the planner's map (``planning.traversable_map``); without it every non-obstacle
    cell counts as traversable. ``distance_field`` is the geodesic distance in cells *from the agent*
    over that map (``planning.geodesic_distance(traversable, agent_mask)``); it is computed when not given,
    over the bounding box of the explored cells plus ``waypoint_radius_cells``.
    """
    obstacle = _check_grid("obstacle", obstacle)
    explored = _check_grid("explored", explored, obstacle.shape)
    agent = _check_cell("agent cell", agent_cell, obstacle.shape)
    if resolution_m <= 0:
        raise ValueError(f"resolution must be positive, got {resolution_m}")
    limit = cfg.max_candidates if max_candidates is None else int(max_candidates)
    if limit < 0:
        raise ValueError(f"max_candidates must be >= 0, got {limit}")

    mask = frontier_mask(obstacle, explored, cfg.fill_pocket_max_cells)
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask.view(np.uint8), connectivity=8)
    keep = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= cfg.min_size_cells]
    if not keep:
        return []

    if traversable is None:
        traversable = ~obstacle
    else:
        traversable = _check_grid("traversable", traversable, obstacle.shape)
    if distance_field is None:
        source = np.zeros(obstacle.shape, bool)
        source[agent] = True
        trav = traversable.copy()
        trav[agent] = True
        # every waypoint is an explored cell: march only over the explored bounding box (plus a margin for
        # paths that skirt it through unknown space), usually far less than the whole map
        window = explored_window(explored, agent, waypoint_radius_cells)
        distance_field = _agent_distance_field(trav, source, window, cfg.distance_field_block_cells)
    elif distance_field.shape != obstacle.shape:
        raise ValueError(f"distance_field has shape {distance_field.shape}, expected {obstacle.shape}")

    rows, cols = np.nonzero(labels)
    lab = labels[rows, cols]
    order = np.argsort(lab, kind="stable")
    rows, cols, lab = rows[order], cols[order], lab[order]
    bounds = np.searchsorted(lab, np.arange(n + 1))
    # where a waypoint may be: known free, traversable, reachable
    candidate = explored & traversable & np.isfinite(distance_field)
    kernel = disk_kernel(waypoint_radius_cells)

    regions = []
    for i in keep:
        cells = np.stack([rows[bounds[i] : bounds[i + 1]], cols[bounds[i] : bounds[i + 1]]], axis=1).astype(np.int64)
        centroid = (float(centroids[i, 1]), float(centroids[i, 0]))  # OpenCV gives (x=col, y=row)
        waypoint, dist_cells = _waypoint(cells, centroid, candidate, distance_field, kernel, waypoint_radius_cells)
        distance_m = dist_cells * resolution_m
        if not math.isfinite(distance_m) and not keep_unreachable:
            continue
        size = len(cells)
        regions.append((cells, size, centroid, waypoint, distance_m, size / (1.0 + distance_m)))
    if not regions:
        return []

    # deterministic: priority, then distance, then position
    ranked = sorted(regions, key=lambda g: (-g[5], g[4], g[3]))
    everything = [
        Frontier(frontier_id=k, cells=g[0], size=g[1], centroid=g[2], waypoint=g[3], distance_m=g[4], priority=g[5])
        for k, g in enumerate(ranked)
    ]
    kept = keep_candidates(everything, limit)
    if len(kept) == len(everything):
        return kept
    return [dataclasses.replace(f, frontier_id=k) for k, f in enumerate(kept)]


def explored_window(explored: np.ndarray, agent_cell: tuple[int, int], margin: int) -> tuple[int, int, int, int]:
    """``(row0, row1, col0, col1)``: the bounding box of the explored cells and the agent, grown by ``margin``
    (for paths that skirt it through unknown space); not clipped to the map."""
    rows, cols = np.nonzero(explored)
    if rows.size == 0:
        rows, cols = np.array([agent_cell[0]]), np.array([agent_cell[1]])
    return (min(int(rows.min()), agent_cell[0]) - margin, max(int(rows.max()), agent_cell[0]) + margin + 1,
            min(int(cols.min()), agent_cell[1]) - margin, max(int(cols.max()), agent_cell[1]) + margin + 1)


def keep_candidates(ranked: list[Frontier], limit: int, keep_nearest: bool = True) -> list[Frontier]:
    """The K candidates out of frontiers ranked by priority: the first ``limit`` (0: all), and with
    ``keep_nearest`` the last of them traded for the nearest reachable frontier where that is not among them.
    Callers that drop frontiers (a blacklist) must drop them *before* this cut: cutting first hands out fewer
    than K, and the nearest can fall out with the dropped ones."""
    if limit < 0:
        raise ValueError(f"max_candidates must be >= 0, got {limit}")
    if not limit or len(ranked) <= limit:
        return list(ranked)
    chosen = ranked[:limit]
    if not keep_nearest:
        return chosen
    nearest = min(ranked, key=lambda f: (f.distance_m, -f.size, f.waypoint))
    if nearest.reachable and not any(f is nearest for f in chosen):
        chosen = ranked[: limit - 1] + [nearest]
    return chosen


def _agent_distance_field(traversable: np.ndarray, source: np.ndarray, window: tuple[int, int, int, int],
                          block: int) -> np.ndarray:
    """``geodesic_distance`` over ``window``, marched on ``block`` x ``block`` cell blocks when ``block`` > 1:
    a block is traversable where any of its cells is (so a passage one cell wide stays open), and every
    cell takes its block's distance in cells (``inf`` outside the window and where unreachable)."""
    if block == 1:
        return geodesic_distance(traversable, source, window=window)
    h, w = traversable.shape
    r0, r1, c0, c1 = _clip_window(window, traversable.shape)
    clipped = (r0, r1, c0, c1)
    coarse = geodesic_distance(block_any(traversable, clipped, block),
                               block_any(source & traversable, clipped, block)) * block
    out = np.full((h, w), np.inf)
    out[r0:r1, c0:c1] = np.repeat(np.repeat(coarse, block, axis=0), block, axis=1)[: r1 - r0, : c1 - c0]
    out[source & traversable] = 0.0
    return out


def _waypoint(
    cells: np.ndarray,
    centroid: tuple[float, float],
    candidate: np.ndarray,
    distance_field: np.ndarray,
    kernel: np.ndarray,
    radius: int,
) -> tuple[tuple[int, int], float]:
    h, w = candidate.shape
    r0, c0 = max(int(cells[:, 0].min()) - radius, 0), max(int(cells[:, 1].min()) - radius, 0)
    r1, c1 = min(int(cells[:, 0].max()) + radius + 1, h), min(int(cells[:, 1].max()) + radius + 1, w)
    region = np.zeros((r1 - r0, c1 - c0), np.uint8)
    region[cells[:, 0] - r0, cells[:, 1] - c0] = 1
    near = cv2.dilate(region, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    rr, cc = np.nonzero(near & candidate[r0:r1, c0:c1])
    if len(rr) == 0:
        d2 = (cells[:, 0] - centroid[0]) ** 2 + (cells[:, 1] - centroid[1]) ** 2
        r, c = cells[int(np.argmin(d2))]
        return (int(r), int(c)), math.inf
    rr, cc = rr + r0, cc + c0
    d2 = (rr - centroid[0]) ** 2 + (cc - centroid[1]) ** 2
    geo = distance_field[rr, cc]
    best = int(np.lexsort((geo, d2))[0])  # closest to the centroid, then the shorter path
    return (int(rr[best]), int(cc[best])), float(geo[best])


def nearest_frontier(frontiers: list[Frontier]) -> Frontier | None:
    """The reachable frontier with the SHORTEST path distance (Yamauchi's rule); ties go to the larger."""
    reachable = [f for f in frontiers if f.reachable]
    if not reachable:
        return None
    return min(reachable, key=lambda f: (f.distance_m, -f.size, f.frontier_id))


def random_frontier(frontiers: list[Frontier], rng: np.random.Generator) -> Frontier | None:
    """A reachable frontier drawn uniformly (the random baseline); ``None`` when there is none."""
    reachable = [f for f in frontiers if f.reachable]
    if not reachable:
        return None
    return reachable[int(rng.integers(len(reachable)))]


__all__ = [
    "Frontier",
    "explored_window",
    "extract_frontiers",
    "fill_small_pockets",
    "frontier_mask",
    "keep_candidates",
    "nearest_frontier",
    "random_frontier",
]
