"""Analytic RGB-D scenes for tests, benchmarks and ``goalvlm demo --synthetic``: a floor plane plus axis-aligned boxes,
rendered by exact ray/plane math in numpy (no meshes, no simulator).

Depth follows the project convention (``geometry``): it is the optical-frame ``z`` of the hit, so a pixel ray
``((u - cx) / fx, (v - cy) / fz, 1)`` hits at parameter ``t == depth``. Pixels that hit nothing hold 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from goalvlm.geometry import CameraIntrinsics, body_to_world, camera_to_body

FLOOR_ID = 0  # instance id of the floor; boxes are numbered from 1, misses are -1
NO_HIT_ID = -1


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in world metres (z up, floor at z = 0)."""

    x0: float
    y0: float
    x1: float
    y1: float
    z0: float = 0.0
    z1: float = 2.5

    @property
    def lo(self) -> np.ndarray:
        return np.array([min(self.x0, self.x1), min(self.y0, self.y1), min(self.z0, self.z1)])

    @property
    def hi(self) -> np.ndarray:
        return np.array([max(self.x0, self.x1), max(self.y0, self.y1), max(self.z0, self.z1)])

    @property
    def centre(self) -> tuple[float, float, float]:
        c = (self.lo + self.hi) / 2.0
        return float(c[0]), float(c[1]), float(c[2])


def pixel_rays_world(
    intr: CameraIntrinsics, pose: tuple[float, float, float], camera_height_m: float, elevation_rad: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Camera origin ``(3,)`` and per-pixel ray directions ``(H, W, 3)`` in the world, scaled so that the
    optical-frame ``z`` of every direction is 1 (ray parameter == depth)."""
    u = np.arange(intr.width, dtype=np.float64)
    v = np.arange(intr.height, dtype=np.float64)
    uu, vv = np.meshgrid(u, v)
    rays_cam = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fz, np.ones_like(uu)], axis=-1)
    # rotations only: zero height and a pose at the origin make the frame changes linear
    rays_body = camera_to_body(rays_cam, 0.0, elevation_rad)
    rays_world = body_to_world(rays_body, (0.0, 0.0, pose[2])).astype(np.float64)
    origin = np.array([pose[0], pose[1], camera_height_m], dtype=np.float64)
    return origin, rays_world


def render_depth(
    intr: CameraIntrinsics,
    pose: tuple[float, float, float],
    camera_height_m: float,
    boxes: list[Box] | tuple[Box, ...] = (),
    elevation_rad: float = 0.0,
    floor: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth ``(H, W)`` float32 metres and instance ids ``(H, W)`` int32 (floor 0, box ``i`` -> ``i + 1``)."""
    origin, rays = pixel_rays_world(intr, pose, camera_height_m, elevation_rad)
    best = np.full(rays.shape[:2], np.inf)
    ids = np.full(rays.shape[:2], NO_HIT_ID, dtype=np.int32)
    if floor and camera_height_m > 0:
        with np.errstate(divide="ignore", invalid="ignore"):
            t_floor = np.where(rays[..., 2] < 0, -camera_height_m / rays[..., 2], np.inf)
        best = t_floor
        ids[np.isfinite(t_floor)] = FLOOR_ID
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / rays
    for index, box in enumerate(boxes):
        # slab method; a zero direction component gives +-inf (or nan on the slab plane, treated as a miss)
        with np.errstate(invalid="ignore"):
            t_a = (box.lo - origin) * inv
            t_b = (box.hi - origin) * inv
        t_near = np.nan_to_num(np.minimum(t_a, t_b), nan=np.inf).max(axis=-1)
        t_far = np.nan_to_num(np.maximum(t_a, t_b), nan=-np.inf).min(axis=-1)
        t_hit = np.where(t_near > 0, t_near, t_far)  # a camera inside a box sees its inner faces
        hit = (t_near <= t_far) & (t_far > 0) & (t_hit < best)
        best = np.where(hit, t_hit, best)
        ids[hit] = index + 1
    depth = np.where(np.isfinite(best), best, 0.0).astype(np.float32)
    return depth, ids


def room_boxes(x0: float, y0: float, x1: float, y1: float, thickness: float = 0.1, height: float = 2.5) -> list[Box]:
    """Four walls around the rectangle ``[x0, x1] x [y0, y1]`` (inner faces on the rectangle)."""
    t = thickness
    return [
        Box(x0 - t, y0 - t, x1 + t, y0, 0.0, height),
        Box(x0 - t, y1, x1 + t, y1 + t, 0.0, height),
        Box(x0 - t, y0, x0, y1, 0.0, height),
        Box(x1, y0, x1 + t, y1, 0.0, height),
    ]


def floor_depth(intr: CameraIntrinsics, camera_height_m: float, elevation_rad: float = 0.0) -> np.ndarray:
    """Depth of an infinite flat floor (0 where a pixel sees no floor)."""
    depth, _ = render_depth(intr, (0.0, 0.0, 0.0), camera_height_m, (), elevation_rad)
    return depth


def heading_to(src: tuple[float, float], dst: tuple[float, float]) -> float:
    return math.atan2(dst[1] - src[1], dst[0] - src[0])
