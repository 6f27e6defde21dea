"""Benchmarks of the hot paths, one module per area.

Each module defines ``BENCHMARKS: dict[str, Callable[[], dict[str, float]]]``; every callable runs its
own warm-up and repetitions and returns flat JSON-ready numbers (e.g. ``{"map_update_median_ms": ..,
"map_update_p90_ms": ..}``). ``goalvlm bench`` runs them all on one core and prints one JSON object.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def time_ms(fn: Callable[[], object], repeats: int = 50, warmup: int = 5) -> dict[str, float]:
    """Median and p90 wall-clock milliseconds of ``fn()``."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e3)
    arr = np.asarray(samples)
    return {"median_ms": float(np.median(arr)), "p90_ms": float(np.percentile(arr, 90))}


def prefixed(name: str, stats: dict[str, float]) -> dict[str, float]:
    return {f"{name}_{k}": round(v, 4) for k, v in stats.items()}
