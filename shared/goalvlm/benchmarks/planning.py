"""Exploration and planning hot paths on a realistic 480 x 480 map: frontier extraction and one FMM plan per
step while an agent walks through a synthetic house and its map grows (so the obstacle map changes near
the agent most steps); ``frontiers_480`` and ``frontiers_960``: frontier extraction one step after another
on a map two thirds explored, at both map sizes. ``fmm_plan`` is the configuration the policy uses (windowed +
reuse); the full-map and windowed variants are reported beside it to show which is faster."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import cv2
import numpy as np

from goalvlm.benchmarks import prefixed
from goalvlm.config import GoalVLMConfig
from goalvlm.frontiers import FrontierTracker, extract_frontiers, nearest_frontier
from goalvlm.planning import Controller, Planner, geodesic_distance

_SIZE = 480


def synthetic_house(seed: int = 0, size: int = _SIZE) -> np.ndarray:
    """A walled house of about 17 x 14 m in a 24 x 24 m map (5 cm cells): 3 x 2 rooms with doors and
    furniture blocks; on a larger map the house is scaled with it (walls and doors keep their width, the
    furniture its size and density). Returns the true obstacle grid."""
    rng = np.random.default_rng(seed)
    k = size / _SIZE

    def scaled(v: int) -> int:
        return round(v * k)

    wall = np.zeros((size, size), np.uint8)
    r0, r1, c0, c1 = scaled(100), scaled(380), scaled(70), scaled(410)
    cv2.rectangle(wall, (c0, r0), (c1, r1), 1, thickness=3)
    col_splits = [c0 + (c1 - c0) // 3, c0 + 2 * (c1 - c0) // 3]
    row_split = r0 + (r1 - r0) // 2
    for c in col_splits:
        cv2.line(wall, (c, r0), (c, r1), 1, thickness=3)
    cv2.line(wall, (c0, row_split), (c1, row_split), 1, thickness=3)
    # doors of 1 m between every pair of neighbouring rooms
    for c in col_splits:
        for lo, hi in ((r0, row_split), (row_split, r1)):
            d = int(rng.integers(lo + scaled(30), hi - scaled(50)))
            wall[d : d + 20, c - 2 : c + 3] = 0
    for lo, hi in ((c0, col_splits[0]), (col_splits[0], col_splits[1]), (col_splits[1], c1)):
        d = int(rng.integers(lo + scaled(30), hi - scaled(50)))
        wall[row_split - 2 : row_split + 3, d : d + 20] = 0
    for _ in range(round(14 * k * k)):  # furniture
        h, w = rng.integers(10, 30, 2)
        r = int(rng.integers(r0 + 8, r1 - h - 8))
        c = int(rng.integers(c0 + 8, c1 - w - 8))
        wall[r : r + h, c : c + w] = 1
    return wall.astype(bool)


def _reveal(true_obstacle: np.ndarray, explored: np.ndarray, cell: tuple[int, int], radius: int) -> None:
    disk = np.zeros(explored.shape, np.uint8)
    cv2.circle(disk, (cell[1], cell[0]), radius, 1, thickness=-1)
    explored |= disk.astype(bool)


def _choose(frontiers: list, rule: str):
    if not frontiers:
        return None
    if rule == "nearest":
        return nearest_frontier(frontiers)
    if rule == "farthest":
        return max(frontiers, key=lambda f: f.distance_m)
    return frontiers[0]  # "ranked": the top of the size / distance ranking, a stand-in for the VLM utility


def walk(seed: int = 0, steps: int = 80, rule: str = "ranked", size: int = _SIZE,
         explored: np.ndarray | None = None, start: tuple[int, int] | None = None) -> list[dict[str, object]]:
    """States of an agent exploring the house: it heads for a frontier chosen by ``rule`` (re-chosen every
    10 steps or on arrival), 5 cells per FORWARD, and its explored disk (3 m) grows every step. Each state:
    obstacle, explored, visited, agent cell, goal cell. ``explored``: what was explored before the walk."""
    cfg = GoalVLMConfig()
    true_obstacle = synthetic_house(seed, size)
    explored = np.zeros(true_obstacle.shape, bool) if explored is None else explored.copy()
    visited = np.zeros(true_obstacle.shape, bool)
    agent = (round(150 * size / _SIZE), round(120 * size / _SIZE)) if start is None else start
    planner = Planner(cfg, true_obstacle.shape)
    tracker = FrontierTracker()
    goal = None
    states = []
    for step in range(steps):
        _reveal(true_obstacle, explored, agent, 60)
        visited[agent] = True
        obstacle = true_obstacle & explored
        if goal is None or step % 10 == 0 or math.dist(agent, goal) < 8:
            trav = planner.traversable(obstacle, visited)
            frontier = _choose(tracker.extract(obstacle, explored, agent, cfg.frontiers, trav), rule)
            if frontier is None:
                break
            goal = frontier.waypoint
        states.append(
            {"obstacle": obstacle.copy(), "explored": explored.copy(), "visited": visited.copy(), "agent": agent,
             "goal": goal}
        )
        res = planner.plan(obstacle, visited, agent, goal)
        path = res.path
        agent = path[min(5, len(path) - 1)]
    return states


def _stats(samples: list[float]) -> dict[str, float]:
    arr = np.asarray(samples)
    return {"median_ms": float(np.median(arr)), "p90_ms": float(np.percentile(arr, 90))}


def _time_plans(states: list[dict[str, object]], windowed: bool, repeats: int = 2) -> list[float]:
    cfg = GoalVLMConfig()
    samples = []
    for _ in range(repeats):
        planner = Planner(cfg, (_SIZE, _SIZE), windowed=windowed)
        ctrl = Controller(cfg, (_SIZE, _SIZE))
        for s in states:
            t0 = time.perf_counter()
            res = planner.plan(s["obstacle"], s["visited"], s["agent"], s["goal"], collision=ctrl.collision)
            ctrl.act((s["agent"][0] + 0.5, s["agent"][1] + 0.5), 0.0, res.short_term_goal, at_goal=False)
            samples.append((time.perf_counter() - t0) * 1e3)
    return samples


def bench_fmm_plan() -> dict[str, float]:
    states = walk(rule="ranked")
    full = _time_plans(states, windowed=False)
    windowed = _time_plans(states, windowed=True)
    out = {}
    out.update(prefixed("fmm_plan", _stats(windowed)))  # what the policy runs
    out.update(prefixed("fmm_plan_windowed", _stats(windowed)))
    out.update(prefixed("fmm_plan_full", _stats(full)))
    # the worst case for windowing: always the farthest frontier
    far = walk(rule="farthest")
    out.update(prefixed("fmm_plan_far_goal_windowed", _stats(_time_plans(far, windowed=True))))
    out.update(prefixed("fmm_plan_far_goal_full", _stats(_time_plans(far, windowed=False))))
    # one bare full-map march, for scale
    s = states[len(states) // 2]
    goal = np.zeros((_SIZE, _SIZE), bool)
    goal[s["goal"]] = True
    trav = Planner(GoalVLMConfig(), (_SIZE, _SIZE)).traversable(s["obstacle"], s["visited"])
    bare = []
    for _ in range(10):
        t0 = time.perf_counter()
        geodesic_distance(trav, goal)
        bare.append((time.perf_counter() - t0) * 1e3)
    out.update(prefixed("fmm_full_march", _stats(bare)))
    return out


def _agent_field(trav: np.ndarray, agent: tuple[int, int]) -> np.ndarray:
    source = np.zeros(trav.shape, bool)
    source[agent] = True
    return geodesic_distance(trav, source)


def _time_frontiers(states: list[dict[str, object]], repeats: int = 2) -> dict[str, list[float]]:
    """Milliseconds per state: the tracker the policy runs (fed every state in turn), and the full extraction,
    each computing the agent's distance field itself and given it."""
    cfg = GoalVLMConfig()
    planner = Planner(cfg, states[0]["obstacle"].shape)
    samples: dict[str, list[float]] = {"tracked": [], "tracked_given_field": [], "full": [], "full_given_field": []}
    for _ in range(repeats):
        tracked, tracked_given = FrontierTracker(), FrontierTracker()
        for s in states:
            trav = planner.traversable(s["obstacle"], s["visited"])
            field = _agent_field(trav, s["agent"])
            maps = (s["obstacle"], s["explored"], s["agent"], cfg.frontiers, trav)
            for name, extract, args in (("tracked", tracked.extract, maps),
                                        ("tracked_given_field", tracked_given.extract, (*maps, field)),
                                        ("full", extract_frontiers, maps),
                                        ("full_given_field", extract_frontiers, (*maps, field))):
                t0 = time.perf_counter()
                extract(*args)
                samples[name].append((time.perf_counter() - t0) * 1e3)
    return samples


def bench_frontiers() -> dict[str, float]:
    """The early walk, one extraction every 4 steps (the policy extracts on replans, every few steps)."""
    samples = _time_frontiers(walk()[::4])
    out = {}
    out.update(prefixed("frontiers", _stats(samples["tracked"])))  # including the geodesic distances from the agent
    out.update(prefixed("frontiers_given_field", _stats(samples["tracked_given_field"])))
    out.update(prefixed("frontiers_full", _stats(samples["full"])))
    out.update(prefixed("frontiers_full_given_field", _stats(samples["full_given_field"])))
    return out


def late_walk(size: int, steps: int = 24) -> list[dict[str, object]]:
    """A large explored area: the house's four left rooms (two thirds of it) explored, then ``steps`` steps of
    a walk on into the rest, each state one step's change (a 3 m disk) from the one before."""
    house = synthetic_house(0, size)
    rows, cols = np.nonzero(house)
    r0, r1, c0, c1 = int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max())
    cut = c0 + 2 * (c1 - c0) // 3
    explored = np.zeros(house.shape, bool)
    explored[r0 : r1 + 1, c0:cut] = True
    start = (r0 + (r1 - r0) // 4, cut - 30)
    return walk(steps=steps, size=size, explored=explored, start=start)


def _bench_frontiers_at(size: int) -> dict[str, float]:
    samples = _time_frontiers(late_walk(size))
    out = {}
    out.update(prefixed(f"frontiers_{size}", _stats(samples["tracked"])))
    out.update(prefixed(f"frontiers_{size}_given_field", _stats(samples["tracked_given_field"])))
    out.update(prefixed(f"frontiers_{size}_full", _stats(samples["full"])))
    out.update(prefixed(f"frontiers_{size}_full_given_field", _stats(samples["full_given_field"])))
    return out


BENCHMARKS: dict[str, Callable[[], dict[str, float]]] = {
    "frontiers": bench_frontiers,
    "frontiers_480": lambda: _bench_frontiers_at(480),
    "frontiers_960": lambda: _bench_frontiers_at(960),
    "fmm_plan": bench_fmm_plan,
}
