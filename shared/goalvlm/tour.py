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


__all__ = ["MAX_TOUR_FRONTIERS", "between_bound_m", "first_leg_latencies"]
