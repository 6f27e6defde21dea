"""Frontier tours: which frontier to go to first so that, over a whole sweep of the near frontiers, the goal
is found after the shortest expected walk.

Choosing one frontier at a time (by utility, or Yamauchi's nearest) leaves small frontiers behind that later
cost a walk back. Here each frontier ``i`` carries a weight ``w_i`` -- the chance the goal is found there --
and a tour visits all of them; its *expected latency* is ``sum_i w_i * (path walked until i is reached)``.
With equal weights the best tour is a minimum-latency sweep (near clusters first); with the reasoner's
weights it detours for a likely frontier only where that pays over the whole tour.

The expected latency is a sum over legs of the leg's length times the weight not yet visited before it,
so the best completion from a visited set and a current frontier does not depend on the order so far: an
exact dynamic programme over subsets (``2^n n^2``), for the few frontiers a tour is planned over.
"""

from __future__ import annotations

import numpy as np

from goalvlm.planning import block_any, geodesic_distance

MAX_TOUR_FRONTIERS = 10  # 2^10 x 10 states: a few ms; beyond that a tour is not worth its cost


def first_leg_latencies(start_m: np.ndarray, between_m: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """For each frontier ``i``, the least expected latency of a tour over every frontier that goes to ``i``
    first. ``start_m[i]``: path from the agent to ``i``; ``between_m[i, j]``: path from ``i`` to ``j``;
    ``weights``: non-negative, not all zero (normalised here)."""
    start = np.asarray(start_m, dtype=np.float64)
    between = np.asarray(between_m, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    n = start.shape[0]
    if start.ndim != 1 or n == 0:
        raise ValueError(f"start_m must be a non-empty 1-D array, got shape {start.shape}")
    if n > MAX_TOUR_FRONTIERS:
        raise ValueError(f"a tour over {n} frontiers is too large (at most {MAX_TOUR_FRONTIERS})")
    if between.shape != (n, n) or w.shape != (n,):
        raise ValueError(f"between_m must be ({n}, {n}) and weights ({n},), got {between.shape} and {w.shape}")
    if not (np.all(np.isfinite(start)) and np.all(np.isfinite(between)) and np.all(np.isfinite(w))):
        raise ValueError("tour distances and weights must be finite")
    if np.any(start < 0) or np.any(between < 0) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("tour distances must be >= 0 and weights >= 0, not all zero")
    w = w / w.sum()
    full = (1 << n) - 1
    bits = 1 << np.arange(n)
    # weight still unvisited for every visited set
    remaining = 1.0 - np.array([w[(s & bits) > 0].sum() for s in range(full + 1)])
    # best[s, j]: least latency still to add, having visited the set s and standing at j (j in s)
    best = np.full((full + 1, n), np.inf)
    best[full] = 0.0
    for s in range(full - 1, 0, -1):
        for k in range(n):
            if s & (1 << k):
                continue
            via = between[:, k] * remaining[s] + best[s | (1 << k), k]
            np.minimum(best[s], via, out=best[s])
    return np.array([start[i] + best[1 << i, i] for i in range(n)])  # the first leg is walked with weight 1


def between_bound_m(points_m: np.ndarray, start_m: np.ndarray) -> np.ndarray:
    """A lower bound of the path between frontiers without marching a field from each: at least the straight
    line, and at least the difference of their paths from the agent (the triangle inequality), which tells
    apart frontiers down different corridors."""
    p = np.asarray(points_m, dtype=np.float64)
    d = np.asarray(start_m, dtype=np.float64)
    straight = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
    return np.maximum(straight, np.abs(d[:, None] - d[None, :]))


def between_geodesic_m(traversable: np.ndarray, waypoints: np.ndarray, resolution_m: float,
                       window: tuple[int, int, int, int] | None = None, block: int = 4) -> np.ndarray:
    """Paths between frontier waypoints (m), marched from each on ``block`` x ``block`` cell blocks of the
    traversable map inside ``window = (row0, row1, col0, col1)`` (the explored box; default: the waypoints'
    box) -- a block is open where any of its cells is, so a one-cell passage stays open and walls thinner
    than two blocks vanish (the planner's map inflates walls by the agent radius, ~9 cells);
    ``inf`` where no path stays inside the window. A march per waypoint on the full map would cost more than
    the rest of a replan; on 20 cm blocks it is a few milliseconds."""
    trav = np.asarray(traversable, dtype=bool)
    pts = np.asarray(waypoints, dtype=np.int64)
    if trav.ndim != 2 or pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"need a 2-D map and (n, 2) waypoints, got {trav.shape} and {pts.shape}")
    if block < 1 or resolution_m <= 0:
        raise ValueError("block must be >= 1 and the resolution positive")
    if window is None:
        window = (int(pts[:, 0].min()), int(pts[:, 0].max()) + 1, int(pts[:, 1].min()), int(pts[:, 1].max()) + 1)
    r0, r1, c0, c1 = (int(v) for v in window)
    r0, c0 = min(max(r0, 0), int(pts[:, 0].min())), min(max(c0, 0), int(pts[:, 1].min()))
    r1 = max(min(r1, trav.shape[0]), int(pts[:, 0].max()) + 1)
    c1 = max(min(c1, trav.shape[1]), int(pts[:, 1].max()) + 1)
    coarse = block_any(trav, (r0, r1, c0, c1), block)
    cells = ((pts[:, 0] - r0) // block, (pts[:, 1] - c0) // block)
    coarse[cells] = True  # a waypoint is traversable by construction; its block must be a source
    n = len(pts)
    out = np.zeros((n, n))
    for i in range(n):
        source = np.zeros_like(coarse)
        source[cells[0][i], cells[1][i]] = True
        out[i] = geodesic_distance(coarse, source)[cells] * block * resolution_m
    return np.minimum(out, out.T)  # one march per direction; the fields differ by discretisation only


__all__ = ["MAX_TOUR_FRONTIERS", "between_bound_m", "between_geodesic_m", "first_leg_latencies"]
