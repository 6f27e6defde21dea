"""Team coordination: map fusion and frontier allocation.

Utilities are an ``(n_agents, n_frontiers)`` matrix, higher is better (the policy's
``U = (1-w) s_vlm + w v_ucb``, possibly minus a distance cost). An allocation is one frontier index per
agent, ``-1`` only when there are no frontiers at all.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

ALLOCATIONS = ("greedy", "optimal", "none")


def fuse_maps(maps: Sequence[np.ndarray]) -> np.ndarray:
    """Element-wise maximum of same-shaped agent maps (e.g. ``(C, H, W)`` float32 semantic maps)."""
    if len(maps) == 0:
        raise ValueError("fuse_maps needs at least one map")
    first = np.asarray(maps[0])
    for i, m in enumerate(maps[1:], start=1):
        if np.shape(m) != first.shape:
            raise ValueError(f"map {i} has shape {np.shape(m)}, map 0 has {first.shape}")
    out = first.astype(np.result_type(*maps), copy=True)
    for m in maps[1:]:
        np.maximum(out, m, out=out)
    return out


def _check_utilities(utilities: np.ndarray) -> np.ndarray:
    u = np.asarray(utilities, dtype=np.float64)
    if u.ndim != 2:
        raise ValueError(f"utilities must be (n_agents, n_frontiers), got shape {u.shape}")
    if np.isnan(u).any():
        raise ValueError("utilities contain NaN")
    return u


def _best(row: np.ndarray, allowed: np.ndarray) -> int:
    """Index of the highest utility among ``allowed`` (lowest index on ties)."""
    masked = np.where(allowed, row, -np.inf)
    best = int(np.argmax(masked))
    if not allowed[best]:  # every allowed utility is -inf
        best = int(np.flatnonzero(allowed)[0])
    return best


def _spare_choice(row: np.ndarray, taken: np.ndarray) -> int:
    # a spare agent prefers a frontier nobody holds (one removed only as a neighbour), then shares the best
    untaken = ~taken
    return _best(row, untaken) if untaken.any() else _best(row, np.ones_like(taken))


def allocate_greedy(
    utilities: np.ndarray,
    frontier_cells: np.ndarray | None = None,
    neighbour_radius_cells: float = 0.0,
    order: Sequence[int] | None = None,
) -> list[int]:
    """Sequential greedy allocation as in the paper.

    Agents choose in ``order`` (default 0, 1, ...): each takes its highest-utility frontier among those
    still available, and that frontier plus every frontier within ``neighbour_radius_cells`` of it
    (``frontier_cells``: ``(n_frontiers, 2)`` row/col, e.g. waypoints) is removed. An agent that finds
    nothing available takes, by its own utility, the best frontier no agent holds, or when every frontier
    is held, the best frontier overall (so every agent has a target whenever one frontier exists).
    """
    u = _check_utilities(utilities)
    n_agents, n_frontiers = u.shape
    agents = list(range(n_agents)) if order is None else [int(a) for a in order]
    if sorted(agents) != list(range(n_agents)):
        raise ValueError(f"order must be a permutation of range({n_agents}), got {list(order or [])}")
    if n_frontiers == 0:
        return [-1] * n_agents
    if frontier_cells is not None and neighbour_radius_cells > 0:
        cells = np.asarray(frontier_cells, dtype=np.float64)
        if cells.shape != (n_frontiers, 2):
            raise ValueError(f"frontier_cells must be ({n_frontiers}, 2), got {cells.shape}")
        close = cdist(cells, cells) <= neighbour_radius_cells
    else:
        close = np.eye(n_frontiers, dtype=bool)

    available = np.ones(n_frontiers, bool)
    taken = np.zeros(n_frontiers, bool)
    result = [-1] * n_agents
    for a in agents:
        if available.any():
            pick = _best(u[a], available)
            available &= ~close[pick]
            available[pick] = False
        else:
            pick = _spare_choice(u[a], taken)
        taken[pick] = True
        result[a] = pick
    return result


def allocate_optimal(utilities: np.ndarray) -> list[int]:
    """The assignment maximising the total utility (Hungarian, ``linear_sum_assignment``), each frontier
    to at most one agent; agents left over when frontiers run out take their own best frontier."""
    u = _check_utilities(utilities)
    n_agents, n_frontiers = u.shape
    if n_frontiers == 0:
        return [-1] * n_agents
    finite = np.where(np.isfinite(u), u, np.nan)
    floor = np.nanmin(finite) if np.isfinite(finite).any() else 0.0
    # -inf would make the problem infeasible for scipy; a very low finite cost keeps it solvable
    cost = np.where(np.isfinite(u), u, floor - 1e6)
    rows, cols = linear_sum_assignment(cost, maximize=True)
    result = [-1] * n_agents
    taken = np.zeros(n_frontiers, bool)
    for r, c in zip(rows, cols, strict=True):
        result[int(r)] = int(c)
        taken[c] = True
    for a in range(n_agents):
        if result[a] < 0:
            result[a] = _spare_choice(u[a], taken)
    return result


def allocate_independent(utilities: np.ndarray) -> list[int]:
    """No coordination: every agent takes its own best frontier (the ``none`` option, for comparison)."""
    u = _check_utilities(utilities)
    if u.shape[1] == 0:
        return [-1] * u.shape[0]
    return [_best(row, np.ones(u.shape[1], bool)) for row in u]


def allocate(
    method: str,
    utilities: np.ndarray,
    frontier_cells: np.ndarray | None = None,
    neighbour_radius_cells: float = 0.0,
) -> list[int]:
    """Dispatch on ``CoordinationConfig.allocation``: ``greedy`` | ``optimal`` | ``none``."""
    if method == "greedy":
        return allocate_greedy(utilities, frontier_cells, neighbour_radius_cells)
    if method == "optimal":
        return allocate_optimal(utilities)
    if method == "none":
        return allocate_independent(utilities)
    raise ValueError(f"unknown allocation {method!r}, expected one of {ALLOCATIONS}")


__all__ = [
    "ALLOCATIONS",
    "allocate",
    "allocate_greedy",
    "allocate_independent",
    "allocate_optimal",
    "fuse_maps",
]
