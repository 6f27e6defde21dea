"""Perception-to-map hot paths: one 160 x 120 frame into a 480 x 480 map (floor <= 5 ms median on one core),
goal projection (with the wall check) and the value-map update (with obstacle occlusion)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from goalvlm.benchmarks import prefixed, time_ms
from goalvlm.config import GoalVLMConfig
from goalvlm.geometry import CameraIntrinsics
from goalvlm.goal_projector import GoalProjector
from goalvlm.mapping import SemanticMap
from goalvlm.synthetic import Box, render_depth, room_boxes
from goalvlm.value_map import ValueMap

_POSES = [(0.3 * i - 1.5, 0.2 * math.sin(i), 0.35 * i) for i in range(12)]


def _scene():
    cfg = GoalVLMConfig()
    intr = CameraIntrinsics.from_config(cfg.camera)
    boxes = room_boxes(-4.0, -3.0, 4.0, 3.0) + [
        Box(1.0, 0.8, 1.8, 1.6, 0.0, 0.8),
        Box(-2.5, -2.2, -1.7, -1.2, 0.0, 1.2),
        Box(2.5, -1.0, 2.8, -0.4, 0.0, 1.9),
    ]
    frames = [render_depth(intr, pose, cfg.camera.height_m, boxes) for pose in _POSES]
    return cfg, intr, frames


def bench_map_update() -> dict[str, float]:
    cfg, intr, frames = _scene()
    smap = SemanticMap(cfg)
    state = {"i": 0}

    def step() -> None:
        i = state["i"] % len(frames)
        state["i"] += 1
        smap.update(frames[i][0], _POSES[i], intr)

    return prefixed("map_update", time_ms(step, repeats=200, warmup=10))


def bench_goal_projection() -> dict[str, float]:
    cfg, intr, frames = _scene()
    smap = SemanticMap(cfg)
    for (depth, _), pose in zip(frames, _POSES, strict=True):
        smap.update(depth, pose, intr)
    obstacle = smap.obstacle_mask()
    # the largest furniture instance seen in each frame plays the detection mask
    cases = []
    for (depth, ids), pose in zip(frames, _POSES, strict=True):
        counts = np.bincount(ids[ids > 4].ravel(), minlength=8) if (ids > 4).any() else np.zeros(8, int)
        target = int(counts.argmax()) if counts.max() > 0 else 1
        cases.append((ids == target, depth, pose))
    projector = GoalProjector(cfg, smap.frame)
    state = {"i": 0}

    def step() -> None:
        mask, depth, pose = cases[state["i"] % len(cases)]
        state["i"] += 1
        projector.observe(0.8, projector.project(mask, depth, pose, intr, obstacle))

    return prefixed("goal_projection", time_ms(step, repeats=200, warmup=10))


def bench_value_map_update() -> dict[str, float]:
    cfg, intr, frames = _scene()
    smap = SemanticMap(cfg)
    for (depth, _), pose in zip(frames, _POSES, strict=True):
        smap.update(depth, pose, intr)
    obstacle = smap.obstacle_mask()
    vmap = ValueMap(cfg, smap.frame)
    state = {"i": 0}

    def step() -> None:
        i = state["i"] % len(frames)
        state["i"] += 1
        vmap.update(0.2 + 0.05 * (i % 10), frames[i][0], _POSES[i], intr, obstacle)

    return prefixed("value_map_update", time_ms(step, repeats=200, warmup=10))


BENCHMARKS: dict[str, Callable[[], dict[str, float]]] = {
    "map_update": bench_map_update,
    "goal_projection": bench_goal_projection,
    "value_map_update": bench_value_map_update,
}
