"""Procedural house generation: one furnished house from a seed (target well under 1 s on one core)."""

from __future__ import annotations

from collections.abc import Callable
from itertools import count

from goalvlm.benchmarks import prefixed, time_ms
from goalvlm.sim.house import generate_house


def _generate() -> dict[str, float]:
    seeds = count()  # a different house every call, so the number covers small and large plans
    return prefixed("house_generate", time_ms(lambda: generate_house(next(seeds)), repeats=20, warmup=2))


BENCHMARKS: dict[str, Callable[[], dict[str, float]]] = {"house_generate": _generate}
