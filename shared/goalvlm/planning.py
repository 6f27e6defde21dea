"""Point-goal planning on the BEV grid: traversable map, Fast Marching geodesics, short-term goal, controller.

Grids are ``(H, W)`` with ``grid[row, col]``; rows follow ``+y`` and columns ``+x`` (see ``goalvlm.geometry``),
so the heading ``theta`` (counter-clockwise from ``+x``) of a step ``(d_row, d_col)`` is ``atan2(d_row, d_col)``.
Distances returned by the grid functions are in cells; the ``*_m`` fields are metres.

One agent step has a budget of a median 20 ms on a 480 x 480 map, and one full-map ``skfmm`` call takes ~45 ms
on one core; the ``Planner`` stays within the budget by two things:

* it marches only inside a window around the agent and the goal (plus a margin), falling back to the
  full map when the goal is unreachable inside the window;
* it keeps the last distance field and reuses it while the goal and the traversable cells of its window
  are unchanged and the agent is still inside it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
import skfmm

from goalvlm.actions import Action
from goalvlm.config import GoalVLMConfig
from goalvlm.geometry import wrap_angle

Window = tuple[int, int, int, int]  # row0, row1, col0, col1 (half-open)

_NEIGHBOURS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)], dtype=np.int64)


def _check_grid(name: str, grid: np.ndarray, shape: tuple[int, int] | None = None) -> np.ndarray:
    grid = np.asarray(grid)
    if grid.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (H, W) grid, got shape {grid.shape}")
    if shape is not None and grid.shape != tuple(shape):
        raise ValueError(f"{name} has shape {grid.shape}, expected {tuple(shape)}")
    if grid.dtype != bool:
        if not np.issubdtype(grid.dtype, np.integer):
            # a float map (e.g. a SemanticMap channel) must be thresholded by the caller, not guessed here
            raise TypeError(f"{name} must be a bool (or 0/1 integer) grid, got dtype {grid.dtype}")
        grid = grid != 0
    return grid


def _check_cell(name: str, cell: tuple[int, int], shape: tuple[int, int]) -> tuple[int, int]:
    r, c = int(cell[0]), int(cell[1])
    if not (0 <= r < shape[0] and 0 <= c < shape[1]):
        raise ValueError(f"{name} {cell} lies outside the {shape} grid")
    return r, c


def disk_kernel(radius_cells: int) -> np.ndarray:
    """A filled disk of the given radius as a ``uint8`` structuring element (``1 x 1`` for radius 0)."""
    radius_cells = max(int(radius_cells), 0)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_cells + 1, 2 * radius_cells + 1))


def dilate_mask(mask: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """``cv2.dilate(mask, kernel) > 0`` for a bool mask, computed on the bounding box of its set cells grown by
    the kernel's reach only: cells farther away cannot change, so the result is identical, and on a map
    that is mostly empty (a trail, a goal, bump marks) it costs a small fraction of the whole-map pass."""
    if mask.dtype != bool or mask.ndim != 2:
        raise ValueError(f"dilate_mask takes a 2-D bool mask, got {mask.dtype} {mask.shape}")
    cells = np.ascontiguousarray(mask).view(np.uint8)
    out = np.zeros(mask.shape, bool)
    x, y, w, h = cv2.boundingRect(cells)
    if w == 0 or h == 0:
        return out
    reach_r, reach_c = kernel.shape[0] // 2, kernel.shape[1] // 2
    r0, r1 = max(y - reach_r, 0), min(y + h + reach_r, mask.shape[0])
    c0, c1 = max(x - reach_c, 0), min(x + w + reach_c, mask.shape[1])
    out[r0:r1, c0:c1] = cv2.dilate(cells[r0:r1, c0:c1], kernel) > 0
    return out


class IncrementalDilation:
    """``dilate_mask(mask, kernel)`` of a mask that changes a little at a time (obstacles, a trail, bump
    marks): each call dilates only the cells within the kernel's reach of what changed since the previous
    call, and keeps the rest."""

    def __init__(self, kernel: np.ndarray) -> None:
        self.kernel = kernel
        self._blocked: np.ndarray | None = None
        self._inflated: np.ndarray | None = None

    def __call__(self, blocked: np.ndarray) -> np.ndarray:
        """The dilated mask (read-only: the next call updates it in place)."""
        if self._blocked is None or self._blocked.shape != blocked.shape:
            inflated = dilate_mask(blocked, self.kernel)
        else:
            inflated = self._inflated
            x, y, w, h = cv2.boundingRect((blocked ^ self._blocked).view(np.uint8))
            if w and h:
                reach_r, reach_c = self.kernel.shape[0] // 2, self.kernel.shape[1] // 2
                rows, cols = blocked.shape
                r0, r1 = max(y - reach_r, 0), min(y + h + reach_r, rows)
                c0, c1 = max(x - reach_c, 0), min(x + w + reach_c, cols)
                # the cells of [r0:r1, c0:c1] see at most one reach further: dilate that crop, keep its middle
                g0, g1 = max(r0 - reach_r, 0), min(r1 + reach_r, rows)
                h0, h1 = max(c0 - reach_c, 0), min(c1 + reach_c, cols)
                inflated.setflags(write=True)
                crop = dilate_mask(np.ascontiguousarray(blocked[g0:g1, h0:h1]), self.kernel)
                inflated[r0:r1, c0:c1] = crop[r0 - g0 : r1 - g0, c0 - h0 : c1 - h0]
        inflated.setflags(write=False)
        self._blocked, self._inflated = blocked.copy(), inflated
        return inflated


def agent_radius_cells(agent_radius_m: float, resolution_m: float) -> int:
    if resolution_m <= 0:
        raise ValueError(f"resolution must be positive, got {resolution_m}")
    return int(math.ceil(agent_radius_m / resolution_m - 1e-9))


def traversable_map(
    obstacle: np.ndarray,
    visited: np.ndarray | None,
    agent_radius_m: float,
    resolution_m: float,
    collision: np.ndarray | None = None,
    inflate: IncrementalDilation | None = None,
) -> np.ndarray:
    """Cells the agent centre may occupy: not within ``agent_radius_m`` of an obstacle, or already visited.

    Unknown cells count as traversable (optimistic planning towards frontiers). Cells the controller
    marked as blocked after a collision (``collision``) are obstacles too, and are dilated the same way;
    visited cells stay free because the agent has demonstrably stood there. ``inflate``: an
    ``IncrementalDilation`` kept from call to call (its kernel the agent radius's disk), to redo only what changed.
    """
    obstacle = _check_grid("obstacle", obstacle)
    kernel = disk_kernel(agent_radius_cells(agent_radius_m, resolution_m))
    if inflate is not None and not np.array_equal(inflate.kernel, kernel):
        raise ValueError(f"the inflation kernel is {inflate.kernel.shape}, the agent radius needs {kernel.shape}")
    blocked = obstacle if collision is None else obstacle | _check_grid("collision", collision, obstacle.shape)
    traversable = ~(dilate_mask(blocked, kernel) if inflate is None else inflate(blocked))
    if visited is not None:
        traversable |= _check_grid("visited", visited, obstacle.shape)
    return traversable


def _march(traversable: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Geodesic distance (cells) from ``goal`` through ``traversable``; ``inf`` where not reachable."""
    sources = goal & traversable
    out = np.full(traversable.shape, np.inf)
    if not sources.any():
        return out
    phi = np.where(sources, 0.0, 1.0)
    try:
        dist = skfmm.distance(np.ma.MaskedArray(phi, mask=~traversable), dx=1.0)
    except ValueError:  # skfmm finds no zero contour, e.g. a one-cell island
        out[sources] = 0.0
        return out
    if np.ma.isMaskedArray(dist):
        # skfmm masks the cells the front never reached: those are unreachable, not at distance 0
        np.copyto(out, dist.data, where=~np.ma.getmaskarray(dist))
    else:
        out[:] = dist
    out[sources] = 0.0
    return out


def geodesic_distance(traversable: np.ndarray, goal_mask: np.ndarray, window: Window | None = None) -> np.ndarray:
    """Fast-Marching distance in cells from the goal cells to every cell; ``inf`` where unreachable.

    Goal cells that are not traversable are not sources (dilate an object goal into free space first).
    With ``window = (row0, row1, col0, col1)`` only that crop is marched (paths may not leave it) and
    every cell outside it is ``inf``.
    """
    traversable = _check_grid("traversable", traversable)
    goal_mask = _check_grid("goal_mask", goal_mask, traversable.shape)
    if window is None:
        return _march(traversable, goal_mask)
    r0, r1, c0, c1 = _clip_window(window, traversable.shape)
    out = np.full(traversable.shape, np.inf)
    out[r0:r1, c0:c1] = _march(traversable[r0:r1, c0:c1], goal_mask[r0:r1, c0:c1])
    return out


def _clip_window(window: Window, shape: tuple[int, int]) -> Window:
    r0, r1, c0, c1 = (int(v) for v in window)
    r0, c0 = max(r0, 0), max(c0, 0)
    r1, c1 = min(r1, shape[0]), min(c1, shape[1])
    if r1 <= r0 or c1 <= c0:
        raise ValueError(f"window {window} does not overlap the {shape} grid")
    return r0, r1, c0, c1


def block_any(grid: np.ndarray, window: Window, block: int) -> np.ndarray:
    """``grid[window]`` on ``block`` x ``block`` cell blocks, padded to whole blocks: a block is True where any
    of its cells is (a traversable map keeps its one-cell passages open)."""
    r0, r1, c0, c1 = window
    nr, nc = -(-(r1 - r0) // block), -(-(c1 - c0) // block)
    padded = np.zeros((nr * block, nc * block), bool)
    padded[: r1 - r0, : c1 - c0] = grid[r0:r1, c0:c1]
    return padded.reshape(nr, block, nc, block).any(axis=(1, 3))


def _segment_clear(traversable: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    # one sample per step along the major axis (a digital line), ties rounded the same way everywhere
    n = max(abs(b[0] - a[0]), abs(b[1] - a[1])) + 1
    rows = np.floor(np.linspace(a[0], b[0], n) + 0.5).astype(np.int64)
    cols = np.floor(np.linspace(a[1], b[1], n) + 0.5).astype(np.int64)
    return bool(traversable[rows, cols].all())


def descend(distance: np.ndarray, start: tuple[int, int], max_cells: int) -> list[tuple[int, int]]:
    """Steepest 8-neighbour descent of a distance field from ``start``; stops at the goal or after
    ``max_cells`` of path length. Only finite (reachable, hence traversable) cells are ever entered."""
    h, w = distance.shape
    path = [start]
    r, c = start
    length = 0.0
    while distance[r, c] > 0.0:
        nb = _NEIGHBOURS + (r, c)
        ok = (nb[:, 0] >= 0) & (nb[:, 0] < h) & (nb[:, 1] >= 0) & (nb[:, 1] < w)
        nb = nb[ok]
        values = distance[nb[:, 0], nb[:, 1]]
        best = int(np.argmin(values))
        if not values[best] < distance[r, c]:
            break  # a flat spot or local minimum of the discrete field: stay
        step = math.hypot(nb[best, 0] - r, nb[best, 1] - c)
        if length + step > max_cells + 1e-9:
            break
        length += step
        r, c = int(nb[best, 0]), int(nb[best, 1])
        path.append((r, c))
    return path


@dataclass(frozen=True)
class PlanResult:
    """One planning step. ``short_term_goal`` is a traversable cell on the descent from the agent."""

    short_term_goal: tuple[int, int]
    distance_m: float  # geodesic agent -> goal; inf when unreachable
    reachable: bool
    path: tuple[tuple[int, int], ...]  # the descent cells from the agent, at most short_term_goal_cells long
    window: Window  # the crop the field was marched in (the full map when not windowed)
    windowed: bool
    reused: bool  # the distance field of the previous call was reused (no FMM this step)


@dataclass
class _FieldCache:
    window: Window
    traversable: np.ndarray  # crop, the one marched
    goal: np.ndarray  # crop of the goal mask
    goal_full_count: int
    distance: np.ndarray  # crop


class Planner:
    """Stateful per-agent FMM planner: windowed marching with a full-map fallback, and field reuse.

    All state lives on the instance; two planners never share a cache.
    """

    def __init__(self, cfg: GoalVLMConfig, frame_shape: tuple[int, int], windowed: bool = True) -> None:
        if len(frame_shape) != 2 or min(frame_shape) <= 0:
            raise ValueError(f"frame_shape must be (H, W) with positive sizes, got {frame_shape}")
        self.shape = (int(frame_shape[0]), int(frame_shape[1]))
        self.resolution_m = cfg.mapping.resolution_m
        self.planning = cfg.planning.model_copy()
        self.windowed = windowed
        # windows larger than this share of the map are marched as the full map (no gain, more fallbacks)
        self.max_window_fraction = 0.6
        self.window_margin_per_cell = 0.25
        # a windowed path this much longer than the straight line may be a detour around a door outside the
        # window: compare with the full map once (the result is cached like any other field)
        self.detour_ratio = 1.6
        self._cache: _FieldCache | None = None
        self._detour_confirmed: bytes | None = None  # the goal whose windowed detour a full march confirmed
        self._route_hint: tuple[bytes, Window] | None = None  # (goal, bounding box of its full-map route)
        self.fmm_calls = 0
        self._inflate: IncrementalDilation | None = None

    def reset(self) -> None:
        self._cache = None
        self._detour_confirmed = None
        self._route_hint = None

    def goal_mask(self, goal: np.ndarray | tuple[int, int], goal_radius_cells: int = 0) -> np.ndarray:
        """The goal as a bool mask, grown by ``goal_radius_cells`` (an object goal sits in obstacle cells:
        grow it into free space so some goal cell is traversable)."""
        if isinstance(goal, np.ndarray) and goal.ndim == 2:
            mask = _check_grid("goal mask", goal, self.shape)
        else:
            r, c = _check_cell("goal cell", goal, self.shape)
            mask = np.zeros(self.shape, bool)
            mask[r, c] = True
        if not mask.any():
            raise ValueError("goal mask is empty")
        if goal_radius_cells > 0:
            mask = dilate_mask(mask, disk_kernel(goal_radius_cells))
        return mask

    def traversable(
        self, obstacle: np.ndarray, visited: np.ndarray | None, collision: np.ndarray | None = None
    ) -> np.ndarray:
        kernel = disk_kernel(agent_radius_cells(self.planning.agent_radius_m, self.resolution_m))
        if self._inflate is None or not np.array_equal(self._inflate.kernel, kernel):
            self._inflate = IncrementalDilation(kernel)
        return traversable_map(obstacle, visited, self.planning.agent_radius_m, self.resolution_m, collision,
                               self._inflate)

    def _window_for(self, agent: tuple[int, int], goal: np.ndarray) -> Window:
        h, w = self.shape
        if not self.windowed:
            return (0, h, 0, w)
        rows, cols = np.nonzero(goal)
        # a long thin box misses doors beside the straight line: widen the margin with the span
        span = math.hypot(max(abs(int(rows.max()) - agent[0]), abs(int(rows.min()) - agent[0])),
                          max(abs(int(cols.max()) - agent[1]), abs(int(cols.min()) - agent[1])))
        m = max(self.planning.plan_window_margin_cells, int(span * self.window_margin_per_cell))
        lo_r, hi_r = min(agent[0], int(rows.min())), max(agent[0], int(rows.max())) + 1
        lo_c, hi_c = min(agent[1], int(cols.min())), max(agent[1], int(cols.max())) + 1
        if self._route_hint is not None and self._route_hint[0] == np.flatnonzero(goal).tobytes():
            hr0, hr1, hc0, hc1 = self._route_hint[1]
            lo_r, hi_r, lo_c, hi_c = min(lo_r, hr0), max(hi_r, hr1), min(lo_c, hc0), max(hi_c, hc1)
        r0, r1 = max(lo_r - m, 0), min(hi_r + m, h)
        c0, c1 = max(lo_c - m, 0), min(hi_c + m, w)
        if (r1 - r0) * (c1 - c0) > self.max_window_fraction * h * w:
            return (0, h, 0, w)
        return (r0, r1, c0, c1)

    def _cached_field(
        self, traversable: np.ndarray, goal: np.ndarray, agent: tuple[int, int]
    ) -> _FieldCache | None:
        cache = self._cache
        if cache is None:
            return None
        r0, r1, c0, c1 = cache.window
        margin = 2  # keep the agent off the window edge, where a crop field is least trustworthy
        full = cache.window == (0, self.shape[0], 0, self.shape[1])
        if not full and not (r0 + margin <= agent[0] < r1 - margin and c0 + margin <= agent[1] < c1 - margin):
            return None
        if not full and int(np.count_nonzero(goal)) != cache.goal_full_count:
            return None  # part of the goal left the window, or the goal changed
        if not np.array_equal(goal[r0:r1, c0:c1], cache.goal):
            return None
        if not np.array_equal(traversable[r0:r1, c0:c1], cache.traversable):
            return None
        return cache

    def plan(
        self,
        obstacle: np.ndarray,
        visited: np.ndarray | None,
        agent_cell: tuple[int, int],
        goal: np.ndarray | tuple[int, int],
        collision: np.ndarray | None = None,
        goal_radius_cells: int = 0,
    ) -> PlanResult:
        """Plan from ``agent_cell`` to ``goal`` (a cell or a bool mask of goal cells).

        ``collision`` is the controller's map of cells found blocked by bumping into them.
        ``goal_radius_cells`` grows the goal first: every cell that close to it counts as arrived, which is
        how an object in obstacle cells becomes a reachable goal (use the stop radius).
        """
        obstacle = _check_grid("obstacle", obstacle, self.shape)
        agent = _check_cell("agent cell", agent_cell, self.shape)
        goal_mask = self.goal_mask(goal, goal_radius_cells)
        traversable = self.traversable(obstacle, visited, collision)
        traversable[agent] = True  # the agent stands here, whatever the map says

        cache = self._cached_field(traversable, goal_mask, agent)
        reused = cache is not None
        if cache is None:
            window = self._window_for(agent, goal_mask)
            cache = self._march_window(traversable, goal_mask, window)
            full = (0, self.shape[0], 0, self.shape[1])
            if window != full:
                d = float(cache.distance[agent[0] - window[0], agent[1] - window[2]])
                goal_key = np.flatnonzero(goal_mask).tobytes()
                if not math.isfinite(d):
                    # unreachable inside the window need not be unreachable: use the whole map
                    cache = self._march_window(traversable, goal_mask, full)
                    self._remember_route(goal_key, cache, agent)
                elif (
                    d > self.detour_ratio * self._straight_line(agent, goal_mask) + 10
                    and goal_key != self._detour_confirmed
                    and not (self._route_hint is not None and self._route_hint[0] == goal_key)
                ):
                    # a long way round inside the window may be a detour the whole map avoids (not asked
                    # again once confirmed, or when the window already holds a full-map route to this goal)
                    whole = self._march_window(traversable, goal_mask, full)
                    if whole.distance[agent] < d - 1.0:
                        cache = whole
                        self._remember_route(goal_key, cache, agent)
                    else:
                        self._detour_confirmed = goal_key
            self._cache = cache

        r0, r1, c0, c1 = cache.window
        local = (agent[0] - r0, agent[1] - c0)
        dist_cells = float(cache.distance[local])
        reachable = math.isfinite(dist_cells)
        if not reachable:
            escape = self._escape_cell(cache, local)
            if escape is not None:
                # boxed in by inflated obstacles (a noisy pose, fresh bump marks): step to the nearest cell
                # from which the goal is reachable
                cell, dist_cells = escape
                return PlanResult(
                    short_term_goal=(cell[0] + r0, cell[1] + c0),
                    distance_m=dist_cells * self.resolution_m,
                    reachable=True,
                    path=(agent, (cell[0] + r0, cell[1] + c0)),
                    window=cache.window,
                    windowed=cache.window != (0, self.shape[0], 0, self.shape[1]),
                    reused=reused,
                )
        if reachable:
            local_path = descend(cache.distance, local, self.planning.short_term_goal_cells)
            crop_trav = cache.traversable
            # the farthest descent cell in straight-line sight, so heading for it never cuts a corner
            # (at least the first descent step, which is adjacent and so needs no sight check)
            stg_local = local_path[min(1, len(local_path) - 1)]
            for cell in reversed(local_path[2:]):
                if _segment_clear(crop_trav, local, cell):
                    stg_local = cell
                    break
            path = tuple((r + r0, c + c0) for r, c in local_path)
            stg = (stg_local[0] + r0, stg_local[1] + c0)
        else:
            path = (agent,)
            stg = agent
        return PlanResult(
            short_term_goal=stg,
            distance_m=dist_cells * self.resolution_m,
            reachable=reachable,
            path=path,
            window=cache.window,
            windowed=cache.window != (0, self.shape[0], 0, self.shape[1]),
            reused=reused,
        )

    def _remember_route(self, goal_key: bytes, cache: _FieldCache, agent: tuple[int, int]) -> None:
        """After a full-map fallback, keep the bounding box of the whole route so the next windows for this
        goal contain it (and stay windowed) instead of failing and falling back every step."""
        if not math.isfinite(cache.distance[agent]):
            return
        route = np.asarray(descend(cache.distance, agent, max_cells=int(cache.distance[agent]) + 2))
        lo, hi = route.min(axis=0), route.max(axis=0)
        self._route_hint = (goal_key, (int(lo[0]), int(hi[0]) + 1, int(lo[1]), int(hi[1]) + 1))

    @staticmethod
    def _straight_line(agent: tuple[int, int], goal: np.ndarray) -> float:
        rows, cols = np.nonzero(goal)
        return float(np.sqrt(((rows - agent[0]) ** 2 + (cols - agent[1]) ** 2).min()))

    def _escape_cell(self, cache: _FieldCache, local: tuple[int, int]) -> tuple[tuple[int, int], float] | None:
        radius = 2 * agent_radius_cells(self.planning.agent_radius_m, self.resolution_m)
        h, w = cache.distance.shape
        r0, r1 = max(local[0] - radius, 0), min(local[0] + radius + 1, h)
        c0, c1 = max(local[1] - radius, 0), min(local[1] + radius + 1, w)
        patch = cache.distance[r0:r1, c0:c1]
        rr, cc = np.nonzero(np.isfinite(patch))
        if len(rr) == 0:
            return None
        hop = np.hypot(rr + r0 - local[0], cc + c0 - local[1])
        keep = hop <= radius
        if not keep.any():
            return None
        total = np.where(keep, hop + patch[rr, cc], np.inf)
        best = int(np.argmin(total))
        return (int(rr[best] + r0), int(cc[best] + c0)), float(total[best])

    def _march_window(self, traversable: np.ndarray, goal: np.ndarray, window: Window) -> _FieldCache:
        r0, r1, c0, c1 = window
        trav = traversable[r0:r1, c0:c1].copy()
        goal_crop = goal[r0:r1, c0:c1].copy()
        self.fmm_calls += 1
        return _FieldCache(window, trav, goal_crop, int(np.count_nonzero(goal)), _march(trav, goal_crop))

    def distance_field(self) -> tuple[Window, np.ndarray] | None:
        """The last marched field (cells) and its window, for inspection."""
        return None if self._cache is None else (self._cache.window, self._cache.distance)


@dataclass(frozen=True)
class ControlState:
    """The key of the cycle guard: the agent's cell and heading bin. Frozen, so it hashes *and* compares
    by value (a key with ``__hash__`` but identity equality would never match a revisit)."""

    row: int
    col: int
    heading_bin: int


@dataclass
class ControllerStatus:
    collided: bool = False  # the last FORWARD did not move
    stuck_steps: int = 0  # consecutive collisions without a successful move
    gave_up: bool = False  # too many bumps or cycles: choose another goal, then reset()
    oscillating: bool = False  # the cycle guard fired on this step
    cycles: int = 0  # times the cycle guard fired since the last reset()
    reason: str = ""


class Controller:
    """Discrete actions from the bearing to the short-term goal, with collision and cycle recovery.

    Positions are continuous cell coordinates ``(row, col)`` as floats (``row = (y - origin_y) / res``),
    so the cell index is ``floor``. Call ``update`` with the new pose at the start of a step (it detects
    collisions and marks ``collision``), plan with ``collision`` OR-ed into the obstacles, then ``act``.
    """

    def __init__(
        self,
        cfg: GoalVLMConfig,
        frame_shape: tuple[int, int],
        cycle_window: int = 60,
        cycle_repeats: int = 3,
        max_cycles: int = 3,
    ) -> None:
        self.shape = (int(frame_shape[0]), int(frame_shape[1]))
        self.resolution_m = cfg.mapping.resolution_m
        self.planning = cfg.planning.model_copy()
        self.small_turn = math.radians(self.planning.small_turn_deg)
        self.turn = math.radians(self.planning.turn_deg)
        # Thresholds that never flip the turn direction: FORWARD within forward_tolerance (at least
        # small_turn / 2); a big turn only when |bearing| > turn - small_turn / 2, so it lands inside the
        # FORWARD band or on the same side; a small turn otherwise, which likewise never crosses past it.
        self.big_turn_above = self.turn - self.small_turn / 2.0
        self.forward_tolerance = min(max(math.radians(self.planning.forward_tolerance_deg), self.small_turn / 2.0),
                                     self.big_turn_above)
        self.collision = np.zeros(self.shape, bool)
        self.status = ControllerStatus()
        self.cycle_window = cycle_window
        self.cycle_repeats = cycle_repeats
        self.max_cycles = max_cycles
        self._history: deque[ControlState] = deque(maxlen=cycle_window)
        self._last_pose: tuple[float, float, float] | None = None
        self._last_action: Action | None = None
        self._updated = False
        self._last_turn_sign = 1

    def reset(self, clear_collisions: bool = False) -> None:
        """Forget stuck and cycle state (call when the goal changes); optionally forget collision marks."""
        self.status = ControllerStatus()
        self._history.clear()
        if clear_collisions:
            self.collision[:] = False

    def state_key(self, agent_rc: tuple[float, float], heading: float) -> ControlState:
        bins = int(round(2 * math.pi / self.small_turn))
        b = int(round(float(wrap_angle(heading)) / self.small_turn)) % bins
        return ControlState(int(math.floor(agent_rc[0])), int(math.floor(agent_rc[1])), b)

    def update(self, agent_rc: tuple[float, float], heading: float) -> bool:
        """Take the new pose; returns True when the previous FORWARD was blocked (and marks the map)."""
        pose = (float(agent_rc[0]), float(agent_rc[1]), float(heading))
        self._updated = True
        self.status.collided = False
        self.status.oscillating = False
        last, action = self._last_pose, self._last_action
        if last is not None and action == Action.FORWARD:
            moved_m = math.hypot(pose[0] - last[0], pose[1] - last[1]) * self.resolution_m
            if moved_m < self.planning.collision_move_threshold_m:
                self.status.collided = True
                self.status.stuck_steps += 1
                self._mark_blocked(pose)
            else:
                self.status.stuck_steps = 0
        key = self.state_key(agent_rc, heading)
        self._history.append(key)
        if sum(1 for k in self._history if k == key) >= self.cycle_repeats:
            self.status.oscillating = True
            self.status.cycles += 1
            self._history.clear()
        if self.status.stuck_steps > self.planning.max_stuck_steps or self.status.cycles > self.max_cycles:
            self.status.gave_up = True
        return self.status.collided

    def _mark_blocked(self, pose: tuple[float, float, float]) -> None:
        """Mark a band of cells just ahead as blocked; it widens with every further bump."""
        radius = self.planning.agent_radius_m / self.resolution_m
        step = self.planning.forward_step_m / self.resolution_m
        half_width = radius * (1.0 + 0.5 * (self.status.stuck_steps - 1))
        half_width = min(half_width, 4.0 * radius)
        r, c, th = pose
        fwd = np.array([math.sin(th), math.cos(th)])  # (d_row, d_col) of the heading
        side = np.array([fwd[1], -fwd[0]])
        ahead = np.arange(radius + 1.0, radius + step + 0.5, 0.5)
        lateral = np.arange(-half_width, half_width + 0.25, 0.5)
        a, l = np.meshgrid(ahead, lateral)
        rows = np.floor(r + a * fwd[0] + l * side[0]).astype(np.int64).ravel()
        cols = np.floor(c + a * fwd[1] + l * side[1]).astype(np.int64).ravel()
        ok = (rows >= 0) & (rows < self.shape[0]) & (cols >= 0) & (cols < self.shape[1])
        self.collision[rows[ok], cols[ok]] = True
        self.collision[int(math.floor(r)), int(math.floor(c))] = False

    def record_turn(self, action: Action, agent_rc: tuple[float, float], heading: float) -> Action:
        """Record a turn the caller chose itself this step (after ``update``), in place of what ``act`` chose."""
        if not action.is_turn:
            raise ValueError(f"record_turn() takes a turn, got {action.name}")
        self._updated = False
        self._last_turn_sign = action.turn_sign()
        self._last_pose = (float(agent_rc[0]), float(agent_rc[1]), float(heading))
        self._last_action = action
        return action

    def bearing(self, agent_rc: tuple[float, float], heading: float, target: tuple[int, int]) -> float:
        d_row = target[0] + 0.5 - agent_rc[0]
        d_col = target[1] + 0.5 - agent_rc[1]
        return float(wrap_angle(math.atan2(d_row, d_col) - heading))

    def act(
        self, agent_rc: tuple[float, float], heading: float, short_term_goal: tuple[int, int], at_goal: bool
    ) -> Action:
        """The next action. STOP only when ``at_goal``; a short-term goal in the agent's own cell (nothing
        to walk to, e.g. an unreachable goal) turns in place to look for a way."""
        if not self._updated:
            self.update(agent_rc, heading)
        self._updated = False
        action = self._choose(agent_rc, heading, short_term_goal, at_goal)
        if action.is_turn:
            self._last_turn_sign = action.turn_sign()
        self._last_pose = (float(agent_rc[0]), float(agent_rc[1]), float(heading))
        self._last_action = action
        return action

    def _choose(
        self, agent_rc: tuple[float, float], heading: float, stg: tuple[int, int], at_goal: bool
    ) -> Action:
        if at_goal:
            self.status.reason = "at goal"
            return Action.STOP
        if self.status.oscillating:
            # break a ping-pong by committing to the last turn direction
            self.status.reason = "cycle guard: forced turn"
            return Action.TURN_LEFT if self._last_turn_sign > 0 else Action.TURN_RIGHT
        here = (int(math.floor(agent_rc[0])), int(math.floor(agent_rc[1])))
        if tuple(stg) == here:
            self.status.reason = "short-term goal is the agent's cell: scanning"
            return Action.TURN_LEFT
        b = self.bearing(agent_rc, heading, stg)
        if abs(b) > self.big_turn_above:
            self.status.reason = f"bearing {math.degrees(b):.0f} deg: turn"
            return Action.TURN_LEFT if b > 0 else Action.TURN_RIGHT
        if abs(b) > self.forward_tolerance:
            self.status.reason = f"bearing {math.degrees(b):.0f} deg: small turn"
            return Action.TURN_LEFT_S if b > 0 else Action.TURN_RIGHT_S
        self.status.reason = "aligned: forward"
        return Action.FORWARD


__all__ = [
    "ControlState",
    "Controller",
    "ControllerStatus",
    "IncrementalDilation",
    "PlanResult",
    "Planner",
    "agent_radius_cells",
    "block_any",
    "descend",
    "dilate_mask",
    "disk_kernel",
    "geodesic_distance",
    "traversable_map",
]


def body_kernel(cfg: GoalVLMConfig) -> np.ndarray:
    """The disc an agent's body covers around its centre cell, with 2 cells to spare for mapping noise."""
    radius = int(math.ceil(cfg.planning.agent_radius_m / cfg.mapping.resolution_m)) + 2
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
