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
    obstacle, explored, agent, limit = _check_inputs(obstacle, explored, agent_cell, cfg, resolution_m,
                                                     max_candidates)
    mask = frontier_mask(obstacle, explored, cfg.fill_pocket_max_cells)
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask.view(np.uint8), connectivity=8)
    keep = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= cfg.min_size_cells]
    if not keep:
        return []
    traversable, distance_field = _planning_maps(obstacle, explored, agent, cfg, traversable, distance_field,
                                                 waypoint_radius_cells)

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
        regions.append((cells, centroid, waypoint, dist_cells))
    return _ranked(regions, resolution_m, limit, keep_unreachable)


def _check_inputs(obstacle: np.ndarray, explored: np.ndarray, agent_cell: tuple[int, int], cfg: FrontierConfig,
                  resolution_m: float, max_candidates: int | None):
    obstacle = _check_grid("obstacle", obstacle)
    explored = _check_grid("explored", explored, obstacle.shape)
    agent = _check_cell("agent cell", agent_cell, obstacle.shape)
    if resolution_m <= 0:
        raise ValueError(f"resolution must be positive, got {resolution_m}")
    limit = cfg.max_candidates if max_candidates is None else int(max_candidates)
    if limit < 0:
        raise ValueError(f"max_candidates must be >= 0, got {limit}")
    return obstacle, explored, agent, limit


def _planning_maps(obstacle: np.ndarray, explored: np.ndarray, agent: tuple[int, int], cfg: FrontierConfig,
                   traversable: np.ndarray | None, distance_field: np.ndarray | None,
                   waypoint_radius_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """The traversable map and the agent's distance field, the defaults where not given."""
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
    return traversable, distance_field


def _ranked(regions: list[tuple[np.ndarray, tuple[float, float], tuple[int, int], float]], resolution_m: float,
            limit: int, keep_unreachable: bool) -> list[Frontier]:
    """Frontiers of ``(cells in raster order, centroid, waypoint, distance in cells)`` regions, ranked and cut."""
    ranked = []
    for cells, centroid, waypoint, dist_cells in regions:
        distance_m = dist_cells * resolution_m
        if not math.isfinite(distance_m) and not keep_unreachable:
            continue
        size = len(cells)
        ranked.append((cells, size, centroid, waypoint, distance_m, size / (1.0 + distance_m)))
    if not ranked:
        return []
    # deterministic: priority, then distance, then position, then the region's first cell (two regions can share
    # a waypoint; the first cell does not depend on how the regions were labelled)
    ranked.sort(key=lambda g: (-g[5], g[4], g[3], (int(g[0][0, 0]), int(g[0][0, 1]))))
    everything = [
        Frontier(frontier_id=k, cells=g[0], size=g[1], centroid=g[2], waypoint=g[3], distance_m=g[4], priority=g[5])
        for k, g in enumerate(ranked)
    ]
    kept = keep_candidates(everything, limit)
    if len(kept) == len(everything):
        return kept
    return [dataclasses.replace(f, frontier_id=k) for k, f in enumerate(kept)]


class FrontierTracker:
    """``extract_frontiers`` over a map that changes a little at a time: each call recomputes the filled
    pockets, the frontier cells, their regions and each region's waypoint neighbourhood only around the
    cells that changed since the previous call, and gives exactly what ``extract_frontiers`` would.

    What a change at a cell can reach: a filled pocket (at most ``fill_pocket_max_cells`` cells) lies within
    that many cells of it, a frontier cell looks at its 4 neighbours, and a region is whatever 8-connected
    frontier cells touch; a region that reaches into the changed area is relabelled as a whole, however far
    it extends. The traversable map and the distance field are read afresh on every call (the agent moves).
    """

    def __init__(self) -> None:
        self._settings: tuple[tuple[int, int], int, int] | None = None
        self._obstacle = self._explored = self._filled = self._mask = self._labels = np.zeros((0, 0), bool)
        self._regions: dict[int, _Region] = {}
        self._next_id = 1

    def extract(
        self,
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
        """What ``extract_frontiers`` returns for these arguments."""
        obstacle, explored, agent, limit = _check_inputs(obstacle, explored, agent_cell, cfg, resolution_m,
                                                         max_candidates)
        self._follow(obstacle, explored, max(int(cfg.fill_pocket_max_cells), 0), max(int(waypoint_radius_cells), 0))
        kept = [r for r in self._regions.values() if len(r.cells) >= cfg.min_size_cells]
        if not kept:
            return []
        traversable, distance_field = _planning_maps(obstacle, explored, agent, cfg, traversable, distance_field,
                                                     waypoint_radius_cells)
        regions = []
        for region in kept:
            waypoint, dist_cells = region.waypoint(explored, traversable, distance_field)
            regions.append((region.cells, region.centroid, waypoint, dist_cells))
        return _ranked(regions, resolution_m, limit, keep_unreachable)

    def _follow(self, obstacle: np.ndarray, explored: np.ndarray, pocket: int, radius: int) -> None:
        """Bring the pockets, frontier cells and regions up to date with this map."""
        shape = obstacle.shape
        if self._settings != (shape, pocket, radius):
            self._settings = (shape, pocket, radius)
            self._filled = np.zeros(shape, bool)
            self._mask = np.zeros(shape, bool)
            self._labels = np.zeros(shape, np.int32)
            self._regions = {}
            changed = (0, shape[0], 0, shape[1])
        else:
            diff = (obstacle ^ self._obstacle) | (explored ^ self._explored)
            x, y, w, h = cv2.boundingRect(diff.view(np.uint8))
            if w == 0 or h == 0:
                return
            changed = (y, y + h, x, x + w)
        self._obstacle, self._explored = obstacle.copy(), explored.copy()
        filled_window = _grown(changed, pocket, shape)
        _refill(self._filled, explored, changed, pocket)
        mask_window = _grown(filled_window, 1, shape)
        _remask(self._mask, self._filled, obstacle, explored, mask_window)
        self._relabel(_grown(mask_window, 1, shape), radius)

    def _relabel(self, window: tuple[int, int, int, int], radius: int) -> None:
        """Relabel the regions with a cell in ``window`` (which holds every changed frontier cell and a ring
        of unchanged cells around them): their cells outside it, and the frontier cells inside it."""
        r0, r1, c0, c1 = window
        labels, shape = self._labels, self._labels.shape
        touched = np.unique(labels[r0:r1, c0:c1])
        outside = []
        for rid in touched[touched > 0].tolist():
            cells = self._regions.pop(int(rid)).cells
            labels[cells[:, 0], cells[:, 1]] = 0
            inside = (cells[:, 0] >= r0) & (cells[:, 0] < r1) & (cells[:, 1] >= c0) & (cells[:, 1] < c1)
            outside.append(cells[~inside])
        rows, cols = np.nonzero(self._mask[r0:r1, c0:c1])
        rows = np.concatenate([rows.astype(np.int64) + r0, *(c[:, 0] for c in outside)])
        cols = np.concatenate([cols.astype(np.int64) + c0, *(c[:, 1] for c in outside)])
        if rows.size == 0:
            return
        br0, bc0 = int(rows.min()), int(cols.min())
        canvas = np.zeros((int(rows.max()) - br0 + 1, int(cols.max()) - bc0 + 1), np.uint8)
        canvas[rows - br0, cols - bc0] = 1
        _, local = cv2.connectedComponents(canvas, connectivity=8)
        lab = local[rows - br0, cols - bc0]
        order = np.lexsort((cols, rows, lab))  # by region, each in raster order
        rows, cols, lab = rows[order], cols[order], lab[order]
        starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
        for a, b in zip(starts.tolist(), [*starts[1:].tolist(), len(lab)], strict=True):
            cells = np.stack([rows[a:b], cols[a:b]], axis=1)
            rid, self._next_id = self._next_id, self._next_id + 1
            self._regions[rid] = _Region.of(cells, radius, shape)
            labels[cells[:, 0], cells[:, 1]] = rid


@dataclass(frozen=True, eq=False)
class _Region:
    """A frontier region and what its waypoint choice needs of it that only its cells decide."""

    cells: np.ndarray  # (n, 2) int64, raster order
    centroid: tuple[float, float]
    near: tuple[np.ndarray, np.ndarray]  # cells within the waypoint radius, nearest the centroid first
    near_d2: np.ndarray  # their squared distances to the centroid
    fallback: tuple[int, int]  # the region's own cell nearest the centroid: where an unreachable one points

    @classmethod
    def of(cls, cells: np.ndarray, radius: int, shape: tuple[int, int]) -> _Region:
        cells.setflags(write=False)  # shared by every Frontier made of this region
        # the same sums and division as OpenCV's centroids, so the same floats as extract_frontiers
        centroid = (float(cells[:, 0].sum()) / len(cells), float(cells[:, 1].sum()) / len(cells))
        h, w = shape
        r0, c0 = max(int(cells[:, 0].min()) - radius, 0), max(int(cells[:, 1].min()) - radius, 0)
        r1, c1 = min(int(cells[:, 0].max()) + radius + 1, h), min(int(cells[:, 1].max()) + radius + 1, w)
        region = np.zeros((r1 - r0, c1 - c0), np.uint8)
        region[cells[:, 0] - r0, cells[:, 1] - c0] = 1
        near = cv2.dilate(region, disk_kernel(radius), borderType=cv2.BORDER_CONSTANT, borderValue=0)
        rr, cc = np.nonzero(near)
        rr, cc = rr.astype(np.int64) + r0, cc.astype(np.int64) + c0
        d2 = (rr - centroid[0]) ** 2 + (cc - centroid[1]) ** 2
        order = np.argsort(d2, kind="stable")  # ties stay in raster order, as in _waypoint's lexsort
        own = (cells[:, 0] - centroid[0]) ** 2 + (cells[:, 1] - centroid[1]) ** 2
        r, c = cells[int(np.argmin(own))]
        return cls(cells, centroid, (rr[order], cc[order]), d2[order], (int(r), int(c)))

    def waypoint(self, explored: np.ndarray, traversable: np.ndarray,
                 distance_field: np.ndarray) -> tuple[tuple[int, int], float]:
        """``_waypoint``'s choice: the candidate nearest the centroid, then the one with the shorter path."""
        rr, cc = self.near
        geo = distance_field[rr, cc]
        ok = np.flatnonzero(explored[rr, cc] & traversable[rr, cc] & np.isfinite(geo))
        if ok.size == 0:
            return self.fallback, math.inf
        tied = ok[self.near_d2[ok] == self.near_d2[ok[0]]]
        best = int(tied[int(np.argmin(geo[tied]))])
        return (int(rr[best]), int(cc[best])), float(geo[best])


def _grown(window: tuple[int, int, int, int], margin: int, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    r0, r1, c0, c1 = window
    return max(r0 - margin, 0), min(r1 + margin, shape[0]), max(c0 - margin, 0), min(c1 + margin, shape[1])


def _refill(filled: np.ndarray, explored: np.ndarray, changed: tuple[int, int, int, int], max_cells: int) -> None:
    """``filled`` (``fill_small_pockets`` of the previous map) brought up to date with ``explored`` after a
    change inside ``changed``: a pocket status can only change within ``max_cells`` of it."""
    shape = explored.shape
    r0, r1, c0, c1 = _grown(changed, max_cells, shape)
    if max_cells <= 0:
        filled[r0:r1, c0:c1] = explored[r0:r1, c0:c1]
        return
    # a pocket reaching into the updated window lies within max_cells - 1 more cells of it; an unknown region
    # the crop cuts at a side that is not the map's reaches farther than that, so it is no pocket
    o0, o1, p0, p1 = _grown(changed, 2 * max_cells, shape)
    unknown = (~explored[o0:o1, p0:p1]).view(np.uint8)
    _, labels, stats, _ = cv2.connectedComponentsWithStats(unknown, connectivity=4)
    small = stats[:, cv2.CC_STAT_AREA] <= max_cells
    small[0] = False
    for cut, side in ((o0 > 0, labels[0]), (o1 < shape[0], labels[-1]), (p0 > 0, labels[:, 0]),
                      (p1 < shape[1], labels[:, -1])):
        if cut:
            small[side] = False
    inner = labels[r0 - o0 : r1 - o0, c0 - p0 : c1 - p0]
    filled[r0:r1, c0:c1] = explored[r0:r1, c0:c1] | small[inner]


def _remask(mask: np.ndarray, filled: np.ndarray, obstacle: np.ndarray, explored: np.ndarray,
            window: tuple[int, int, int, int]) -> None:
    """``frontier_mask`` written into ``mask`` over ``window`` (from the filled map one cell around it)."""
    r0, r1, c0, c1 = window
    g0, g1, h0, h1 = _grown(window, 1, mask.shape)
    unknown = (~filled[g0:g1, h0:h1]).view(np.uint8)
    near_unknown = cv2.dilate(unknown, _CROSS, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    free = explored[r0:r1, c0:c1] & ~obstacle[r0:r1, c0:c1]
    mask[r0:r1, c0:c1] = free & near_unknown[r0 - g0 : r1 - g0, c0 - h0 : c1 - h0]


def explored_window(explored: np.ndarray, agent_cell: tuple[int, int], margin: int) -> tuple[int, int, int, int]:
    """``(row0, row1, col0, col1)``: the bounding box of the explored cells and the agent, grown by ``margin``
    (for paths that skirt it through unknown space); not clipped to the map."""
    x, y, w, h = cv2.boundingRect(np.ascontiguousarray(explored).view(np.uint8))
    if w == 0 or h == 0:
        x, y, w, h = agent_cell[1], agent_cell[0], 1, 1
    return (min(y, agent_cell[0]) - margin, max(y + h - 1, agent_cell[0]) + margin + 1,
            min(x, agent_cell[1]) - margin, max(x + w - 1, agent_cell[1]) + margin + 1)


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
    "FrontierTracker",
    "explored_window",
    "extract_frontiers",
    "fill_small_pockets",
    "frontier_mask",
    "keep_candidates",
    "nearest_frontier",
    "random_frontier",
]
