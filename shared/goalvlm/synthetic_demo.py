"""``goalvlm demo --synthetic --out DIR``: the mapping pipeline alone, without the simulator or any model.

It uses no renderer, detector or text encoder, so a failure here is in mapping or goal projection. A scripted
agent walks a synthetic two-room house (analytic floor + box walls and furniture, rendered by ray/plane math in
``goalvlm.synthetic``) with the paper's discrete actions. Every step's 160 x 120 depth frame goes through the
mapper, the value map and the GoalProjector; the goal (a "refrigerator") is confirmed after two consistent
detections. Writes the maps as PNGs and a ``summary.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from goalvlm.actions import Action
from goalvlm.config import GoalVLMConfig
from goalvlm.geometry import CameraIntrinsics, wrap_angle
from goalvlm.goal_projector import GoalProjector
from goalvlm.mapping import SemanticMap
from goalvlm.synthetic import Box, render_depth, room_boxes
from goalvlm.value_map import ValueMap

GOAL_NAME = "refrigerator"
MIN_GOAL_PIXELS = 30  # the stand-in detector fires when this much of the goal is in view


def build_house() -> tuple[list[Box], dict[int, str]]:
    """Two rooms (x < 0.5 and x > 0.5) joined by a wide door, with furniture. Returns boxes and id -> name."""
    boxes = room_boxes(-4.0, -3.0, 4.0, 3.0)
    names = {i + 1: "wall" for i in range(len(boxes))}
    extra = [
        ("wall", Box(0.5, -3.0, 0.6, 0.8, 0.0, 2.5)),  # partition; the door is y in [0.8, 3]
        ("sofa", Box(-3.5, -2.8, -2.0, -2.0, 0.0, 0.8)),
        ("table", Box(-1.8, -1.6, -0.8, -0.8, 0.0, 0.75)),
        ("cabinet", Box(1.5, 2.3, 2.5, 2.9, 0.0, 1.0)),
        (GOAL_NAME, Box(3.0, -2.6, 3.7, -1.9, 0.0, 1.8)),
        ("plant", Box(-3.6, 2.3, -3.2, 2.7, 0.0, 1.2)),
    ]
    for name, box in extra:
        boxes.append(box)
        names[len(boxes)] = name
    return boxes, names


def scripted_actions(cfg: GoalVLMConfig, start: tuple[float, float, float], waypoints: list[tuple[float, float]]):
    """Discrete actions that look around once, then visit the waypoints, then look around again."""
    turn = math.radians(cfg.planning.turn_deg)
    small = math.radians(cfg.planning.small_turn_deg)
    step = cfg.planning.forward_step_m
    full_turn = int(round(2 * math.pi / turn))
    actions = [Action.TURN_LEFT] * full_turn
    x, y, th = start
    for wx, wy in waypoints:
        error = float(wrap_angle(math.atan2(wy - y, wx - x) - th))
        while abs(error) > small / 2:
            big = abs(error) >= turn - small / 2
            action = (Action.TURN_LEFT if error > 0 else Action.TURN_RIGHT) if big else (
                Action.TURN_LEFT_S if error > 0 else Action.TURN_RIGHT_S
            )
            delta = (turn if big else small) * action.turn_sign()
            actions.append(action)
            th += delta
            error -= delta
        n = int(math.hypot(wx - x, wy - y) / step)
        actions += [Action.FORWARD] * n
        x, y = x + n * step * math.cos(th), y + n * step * math.sin(th)
    actions += [Action.TURN_RIGHT] * full_turn
    return actions


def apply(cfg: GoalVLMConfig, pose: tuple[float, float, float], action: Action) -> tuple[float, float, float]:
    x, y, th = pose
    if action == Action.FORWARD:
        d = cfg.planning.forward_step_m
        return (x + d * math.cos(th), y + d * math.sin(th), th)
    if action.is_turn:
        deg = cfg.planning.turn_deg if action in (Action.TURN_LEFT, Action.TURN_RIGHT) else cfg.planning.small_turn_deg
        return (x, y, float(wrap_angle(th + action.turn_sign() * math.radians(deg))))
    return pose


def stand_in_confidence(pose: tuple[float, float, float], goal_xy: tuple[float, float]) -> float:
    """A stand-in for the reasoner's per-step confidence: high when the view points at the goal's room."""
    bearing = math.atan2(goal_xy[1] - pose[1], goal_xy[0] - pose[0])
    alignment = math.cos(float(wrap_angle(bearing - pose[2])))
    room_bonus = 0.2 if pose[0] > 0.5 else 0.0
    return float(np.clip(0.3 + 0.35 * alignment + room_bonus, 0.0, 1.0))


def _crop_bounds(mask: np.ndarray, margin: int = 10) -> tuple[int, int, int, int]:
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return 0, mask.shape[0], 0, mask.shape[1]
    return (max(0, rows.min() - margin), min(mask.shape[0], rows.max() + margin + 1),
            max(0, cols.min() - margin), min(mask.shape[1], cols.max() + margin + 1))


def _to_png(img: np.ndarray, bounds: tuple[int, int, int, int], scale: int = 3) -> np.ndarray:
    r0, r1, c0, c1 = bounds
    crop = img[r0:r1, c0:c1][::-1]  # rows grow with +y: flip so that +y is up
    return cv2.resize(crop, (crop.shape[1] * scale, crop.shape[0] * scale), interpolation=cv2.INTER_NEAREST)


def render_maps(smap: SemanticMap, vmap: ValueMap, path: list[tuple[int, int]], goal_cell, true_goal_cell):
    explored, obstacle = smap.explored_mask(), smap.obstacle_mask()
    bounds = _crop_bounds(explored | obstacle)
    grey = np.full((*explored.shape, 3), 255, np.uint8)
    grey[explored] = (225, 225, 225)
    grey[obstacle] = (60, 60, 60)
    images = {
        "obstacle": _to_png(np.where(obstacle, 0, 255).astype(np.uint8), bounds),
        "explored": _to_png(np.where(explored, 255, 0).astype(np.uint8), bounds),
    }
    value = cv2.applyColorMap((np.clip(vmap.mean, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    images["value_map"] = _to_png(value, bounds)
    ucb = vmap.ucb()
    ucb_u8 = ((ucb - ucb.min()) / max(float(ucb.max() - ucb.min()), 1e-6) * 255).astype(np.uint8)
    images["value_ucb"] = _to_png(cv2.applyColorMap(ucb_u8, cv2.COLORMAP_MAGMA), bounds)
    overlay = grey.copy()
    overlay[smap.visited_mask()] = (230, 160, 60)
    for (ra, ca), (rb, cb) in zip(path, path[1:], strict=False):
        cv2.line(overlay, (ca, ra), (cb, rb), (200, 90, 20), 1)
    if true_goal_cell is not None:
        cv2.circle(overlay, (true_goal_cell[1], true_goal_cell[0]), 4, (0, 160, 0), 1)
    if goal_cell is not None:
        cv2.drawMarker(overlay, (goal_cell[1], goal_cell[0]), (0, 0, 230), cv2.MARKER_CROSS, 7, 2)
    images["map"] = _to_png(overlay, bounds)
    return images


def run(out: Path, cfg: GoalVLMConfig | None = None) -> dict:
    cfg = cfg or GoalVLMConfig()
    intr = CameraIntrinsics.from_config(cfg.camera)
    boxes, names = build_house()
    goal_id = next(i for i, n in names.items() if n == GOAL_NAME)
    goal_box = boxes[goal_id - 1]
    goal_xy = goal_box.centre[:2]
    smap = SemanticMap(cfg)
    vmap = ValueMap(cfg, smap.frame)
    projector = GoalProjector(cfg, smap.frame)

    pose = (-2.5, 0.0, 0.0)
    actions = scripted_actions(cfg, pose, [(-0.3, 1.9), (1.5, 1.6), (2.0, -0.5)])
    path, confirmed_at, confirmed = [smap.frame.pose_to_cell(pose)], None, None
    timings = {"render": 0.0, "map": 0.0, "value": 0.0, "goal": 0.0}
    for step, action in enumerate([None, *actions]):
        if action is not None:
            pose = apply(cfg, pose, action)
            path.append(smap.frame.pose_to_cell(pose))
        t0 = time.perf_counter()
        depth, ids = render_depth(intr, pose, cfg.camera.height_m, boxes)
        t1 = time.perf_counter()
        smap.update(depth, pose, intr)
        smap.mark_visited(pose)
        t2 = time.perf_counter()
        vmap.update(stand_in_confidence(pose, goal_xy), depth, pose, intr, smap.obstacle_mask())
        t3 = time.perf_counter()
        goal_mask = ids == goal_id
        observation = None
        if goal_mask.sum() >= MIN_GOAL_PIXELS:
            observation = projector.project(goal_mask, depth, pose, intr, smap.obstacle_mask())
        score = 0.8 if observation is not None else 0.0
        confirmed = projector.observe(score, observation)
        if confirmed is not None and confirmed_at is None:
            confirmed_at = step
        t4 = time.perf_counter()
        for key, dt in zip(timings, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            timings[key] += dt

    out.mkdir(parents=True, exist_ok=True)
    true_goal_cell = smap.frame.pose_to_cell((*goal_xy, 0.0))
    images = render_maps(smap, vmap, path, None if confirmed is None else confirmed.centroid_cell, true_goal_cell)
    written = []
    for name, img in images.items():
        file = out / f"{name}.png"
        if not cv2.imwrite(str(file), img):
            raise OSError(f"could not write {file}")
        written.append(file.name)
    n_steps = len(actions) + 1
    summary = {
        "steps": n_steps,
        "goal": GOAL_NAME,
        "goal_true_xy": [round(v, 3) for v in goal_xy],
        "goal_confirmed": confirmed is not None,
        "goal_confirmed_at_step": confirmed_at,
        "goal_estimate_xy": None if confirmed is None else [round(v, 3) for v in confirmed.centroid_world],
        # the estimate is the centroid of the visible faces, so it sits in front of the box centre
        "goal_error_m": None if confirmed is None else round(math.dist(confirmed.centroid_world, goal_xy), 3),
        "explored_m2": round(float(smap.explored_mask().sum()) * cfg.mapping.resolution_m**2, 2),
        "obstacle_cells": int(smap.obstacle_mask().sum()),
        "mean_ms_per_step": {k: round(v / n_steps * 1e3, 3) for k, v in timings.items()},
        "files": written,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="goalvlm demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/demo"), help="folder for the map PNGs")
    parser.add_argument("--config", type=Path, default=None, help="YAML config (defaults: the paper's)")
    args = parser.parse_args(argv)
    try:
        cfg = GoalVLMConfig.load(args.config)
        summary = run(args.out, cfg)
    except (OSError, ValueError) as exc:
        print(f"goalvlm demo: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(summary, indent=2))
    print(f"wrote {', '.join(summary['files'])} and summary.json to {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
