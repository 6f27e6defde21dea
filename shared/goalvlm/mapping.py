"""One agent's global bird's-eye-view semantic map, built from RGB-D frames (the SemExp / GoalVLM mapper).

Per frame: every valid depth pixel is back-projected with the dual-focal intrinsics (``geometry``), lifted by
the camera height and pitch, and placed by the agent pose; the points are splatted into a ``V x V x Z x C``
voxel grid around the agent and height-sliced:

* obstacle = points per column within the band ``[25 cm, h_s + 50 cm]`` reach ``tau_obs``;
* explored = points per column at any height reach ``tau_exp`` (floor points mark free explored space);
* semantic channel ``k`` = weight of class-``k`` points within the obstacle band (SemExp), over ``tau_obs``.

Implementation choices (equivalent to the paper's pipeline, and much cheaper):

* The Z axis of the voxel grid is only ever summed over two height slices (the obstacle band and all heights),
  so points are counted straight into those two slices (``np.bincount`` over the column index): the same
  numbers as summing a full ``V x V x Z`` grid, without allocating it.
* SemExp splats into an egocentric grid and then rotates/translates it into the global map with bilinear
  resampling. Here points are placed in world coordinates first and splatted directly into a world-aligned
  window of the global map (agent cell +- the vision range), then merged with ``np.maximum``: the same
  registration without a resampling blur, and only the window is touched.
* Nearest-cell splatting leaves gaps between the far floor rows of a low-resolution frame (at 5 m one
  160 x 120 row spans ~4 cells), which would show up as spurious frontiers. The frame's explored slice is
  therefore closed morphologically with a kernel just large enough to bridge that row spacing (computed from
  the intrinsics and camera height, at most 9 cells).
* Vision range is a disc: points farther than ``vision_range_m`` horizontally from the camera are ignored.

Channel values are binary (0 / 1) for obstacle, explored and visited and in ``[0, 1]`` for semantic channels,
so maps of several agents fuse with an element-wise maximum (``fuse``).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from goalvlm.config import GoalVLMConfig
from goalvlm.geometry import CameraIntrinsics, MapFrame, backproject, body_to_world, camera_mount, camera_to_body

OBSTACLE, EXPLORED, VISITED = 0, 1, 2
NUM_BASE_CHANNELS = 3  # semantic channels follow from index 3

Window = tuple[int, int, int, int]  # (r0, r1, c0, c1), half-open
_MAX_CLOSE_RADIUS = 4


def agent_window(frame: MapFrame, x: float, y: float, radius_cells: int) -> Window:
    """The map window ``(r0, r1, c0, c1)`` (half-open, clipped to the map) of cells within ``radius_cells``
    of the cell under ``(x, y)``; empty (``r0 == r1``) when that square misses the map."""
    row, col = frame.world_to_cell(x, y)
    row, col = int(row), int(col)
    n = frame.size_cells
    r0, r1 = max(0, row - radius_cells), min(n, row + radius_cells + 1)
    c0, c1 = max(0, col - radius_cells), min(n, col + radius_cells + 1)
    if r0 >= r1 or c0 >= c1:
        return (0, 0, 0, 0)
    return (r0, r1, c0, c1)


def valid_depth_mask(depth: np.ndarray, min_depth_m: float, max_depth_m: float) -> np.ndarray:
    """Pixels with a usable measurement: finite and within ``[min_depth, max_depth]`` (0 / NaN are invalid)."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth >= min_depth_m) & (depth <= max_depth_m)


def check_depth(depth: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.shape != (intr.height, intr.width):
        expected = (intr.height, intr.width)
        raise ValueError(f"depth must be (H, W) = {expected} to match the intrinsics, got {depth.shape}")
    if not np.issubdtype(depth.dtype, np.number):
        raise ValueError(f"depth must be numeric metres, got dtype {depth.dtype}")
    return depth.astype(np.float32, copy=False)


def check_pose(pose: tuple[float, float, float]) -> tuple[float, float, float]:
    try:
        x, y, theta = (float(v) for v in pose)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"pose must be (x, y, theta), got {pose!r}") from exc
    if not all(math.isfinite(v) for v in (x, y, theta)):
        raise ValueError(f"pose must be finite, got {pose!r}")
    return x, y, theta


class SemanticMap:
    """An agent's global BEV map ``grid`` of shape ``(C, H, W)``: obstacle, explored, visited, semantic..."""

    def __init__(self, cfg: GoalVLMConfig, frame: MapFrame | None = None):
        self.cfg = cfg
        self.frame = frame if frame is not None else MapFrame.from_config(cfg.mapping)
        self.num_semantic = int(cfg.mapping.num_semantic_channels)
        if self.num_semantic < 0:
            raise ValueError("num_semantic_channels must be >= 0")
        self.grid = np.zeros((NUM_BASE_CHANNELS + self.num_semantic, *self.frame.shape), dtype=np.float32)
        self.radius_cells = int(math.ceil(cfg.mapping.vision_range_m / self.frame.resolution_m)) + 1
        self._close_kernels: dict[tuple[CameraIntrinsics, float], np.ndarray | None] = {}

    # ------------------------------------------------------------------ updates
    def update(
        self,
        depth: np.ndarray,
        pose: tuple[float, float, float],
        intr: CameraIntrinsics,
        semantic: np.ndarray | None = None,
        *,
        camera_height_m: float | None = None,
        elevation_rad: float | None = None,
        roll_rad: float | None = None,
    ) -> Window:
        """Splat one depth frame taken at ``pose`` into the map; returns the changed window.

        ``semantic`` is either ``(H, W)`` integer class labels (negative = none) or ``(H, W, S)`` per-pixel class
        weights in ``[0, 1]``. ``camera_height_m`` / ``elevation_rad`` override the configured camera height and
        pitch for this frame (drones change altitude); the obstacle band top follows the camera height.
        The agent's own footprint is not marked here: call ``mark_visited`` once per step.
        """
        depth = check_depth(depth, intr)
        x, y, theta = check_pose(pose)
        cam = self.cfg.camera
        height, elevation, roll = camera_mount(cam, camera_height_m, elevation_rad, roll_rad)
        sem = self._check_semantic(semantic, depth.shape)

        valid = valid_depth_mask(depth, cam.min_depth_m, cam.max_depth_m)
        points_cam = backproject(depth, intr)[valid]
        points = body_to_world(camera_to_body(points_cam, height, elevation, roll), (x, y, theta))
        sem_flat = None if sem is None else sem[valid]
        band_top = height + self.cfg.mapping.obstacle_height_margin_m
        return self._splat(points, (x, y), sem_flat, band_top, self._close_kernel(intr, height))

    def update_points(
        self,
        points_world: np.ndarray,
        camera_xy: tuple[float, float],
        semantic: np.ndarray | None = None,
        *,
        camera_height_m: float | None = None,
        intrinsics: CameraIntrinsics | None = None,
    ) -> Window:
        """Splat an already registered point cloud ``(N, 3)`` (world x, y and height above the floor), seen from
        ``camera_xy``; for sensors whose full 6-DoF pose is known (e.g. a tilted, rolled handheld camera).
        ``semantic`` is ``(N,)`` labels or ``(N, S)`` weights. Non-finite points are ignored. ``intrinsics``:
        the sensor that produced the points (the explored cells are closed for its row spacing; default the
        configured camera)."""
        pts = np.asarray(points_world, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points_world must be (N, 3), got {pts.shape}")
        cx, cy = (float(v) for v in camera_xy)
        if not (math.isfinite(cx) and math.isfinite(cy)):
            raise ValueError(f"camera_xy must be finite, got {camera_xy!r}")
        sem = None
        if semantic is not None:
            sem = self._check_semantic(semantic, (pts.shape[0],))
        keep = np.isfinite(pts).all(axis=1)
        if sem is not None:
            sem = sem[keep]
        height = self.cfg.camera.height_m if camera_height_m is None else float(camera_height_m)
        band_top = height + self.cfg.mapping.obstacle_height_margin_m
        intr = CameraIntrinsics.from_config(self.cfg.camera) if intrinsics is None else intrinsics
        return self._splat(pts[keep], (cx, cy), sem, band_top, self._close_kernel(intr, height))

    def mark_visited(self, pose: tuple[float, float, float]) -> None:
        """Mark the agent footprint (a disc of the agent radius) visited; the agent's own cells are explored."""
        x, y, _ = check_pose(pose)
        row, col = self.frame.world_to_cell(x, y)
        radius = max(0, int(round(self.cfg.planning.agent_radius_m / self.frame.resolution_m)))
        # the disc is drawn in the square around it only: the same cells as on the whole map, at a fraction of it
        r0, r1, c0, c1 = agent_window(self.frame, x, y, radius)
        if r0 == r1:
            return
        footprint = np.zeros((r1 - r0, c1 - c0), dtype=np.uint8)
        cv2.circle(footprint, (int(col) - c0, int(row) - r0), radius, 1, thickness=-1)
        hit = footprint.astype(bool)
        self.grid[VISITED, r0:r1, c0:c1][hit] = 1.0
        self.grid[EXPLORED, r0:r1, c0:c1][hit] = 1.0

    def fuse(self, other: SemanticMap | np.ndarray) -> None:
        """Element-wise max with another map of the same frame and channels (multi-agent fusion)."""
        grid = other.grid if isinstance(other, SemanticMap) else np.asarray(other, dtype=np.float32)
        if grid.shape != self.grid.shape:
            raise ValueError(f"cannot fuse a map of shape {grid.shape} into {self.grid.shape}")
        np.maximum(self.grid, grid, out=self.grid)

    # ------------------------------------------------------------------ views
    def obstacle_mask(self) -> np.ndarray:
        return self.grid[OBSTACLE] >= 0.5

    def explored_mask(self) -> np.ndarray:
        return self.grid[EXPLORED] >= 0.5

    def visited_mask(self) -> np.ndarray:
        return self.grid[VISITED] >= 0.5

    def semantic_mask(self, k: int) -> np.ndarray:
        if not 0 <= k < self.num_semantic:
            raise ValueError(f"semantic channel {k} out of range [0, {self.num_semantic})")
        return self.grid[NUM_BASE_CHANNELS + k] >= 0.5

    def copy(self) -> SemanticMap:
        clone = SemanticMap.__new__(SemanticMap)
        clone.cfg = self.cfg
        clone.frame = self.frame
        clone.num_semantic = self.num_semantic
        clone.grid = self.grid.copy()
        clone.radius_cells = self.radius_cells
        clone._close_kernels = self._close_kernels
        return clone

    # ------------------------------------------------------------------ internals
    def _check_semantic(self, semantic: np.ndarray | None, pixel_shape: tuple[int, ...]) -> np.ndarray | None:
        if semantic is None:
            return None
        if self.num_semantic == 0:
            raise ValueError("a semantic input needs mapping.num_semantic_channels > 0")
        sem = np.asarray(semantic)
        if sem.shape == pixel_shape and np.issubdtype(sem.dtype, np.integer):
            if sem.size and sem.max() >= self.num_semantic:
                raise ValueError(f"semantic label {int(sem.max())} >= num_semantic_channels {self.num_semantic}")
            return sem.astype(np.int64, copy=False)
        if sem.shape == (*pixel_shape, self.num_semantic):
            sem = sem.astype(np.float32, copy=False)
            if not np.isfinite(sem).all() or sem.min(initial=0.0) < 0.0 or sem.max(initial=0.0) > 1.0:
                raise ValueError("semantic weights must be finite and in [0, 1]")
            return sem
        raise ValueError(
            f"semantic must be integer labels of shape {pixel_shape} or weights of shape "
            f"{(*pixel_shape, self.num_semantic)}, got {sem.dtype} {sem.shape}"
        )

    def _close_kernel(self, intr: CameraIntrinsics, camera_height_m: float) -> np.ndarray | None:
        key = (intr, round(camera_height_m, 3))
        if key not in self._close_kernels:
            # spacing of consecutive floor rows at the far end of the range: d(range)/d(row) = range^2 / (h f_z)
            far = min(self.cfg.mapping.vision_range_m, self.cfg.camera.max_depth_m)
            spacing = far**2 / (max(camera_height_m, 0.05) * intr.fz * self.frame.resolution_m)
            self._close_kernels[key] = _closing_kernel(spacing)
        return self._close_kernels[key]

    def _splat(
        self,
        points: np.ndarray,
        camera_xy: tuple[float, float],
        semantic: np.ndarray | None,
        band_top: float,
        close_kernel: np.ndarray | None,
    ) -> Window:
        mcfg = self.cfg.mapping
        window = agent_window(self.frame, camera_xy[0], camera_xy[1], self.radius_cells)
        r0, r1, c0, c1 = window
        if r0 == r1:
            return window
        dx = points[:, 0] - np.float32(camera_xy[0])
        dy = points[:, 1] - np.float32(camera_xy[1])
        rows, cols = self.frame.world_to_cell(points[:, 0], points[:, 1])
        keep = (dx * dx + dy * dy <= np.float32(mcfg.vision_range_m**2)) & (rows >= r0) & (rows < r1)
        keep &= (cols >= c0) & (cols < c1)
        h, w = r1 - r0, c1 - c0
        flat = ((rows[keep] - r0) * w + (cols[keep] - c0)).astype(np.intp)
        z = points[keep, 2]
        in_band = (z >= np.float32(mcfg.obstacle_min_height_m)) & (z <= np.float32(band_top))

        all_heights = np.bincount(flat, minlength=h * w).reshape(h, w)
        band = np.bincount(flat[in_band], minlength=h * w).reshape(h, w)
        explored = (all_heights >= mcfg.explored_threshold).astype(np.uint8)
        if close_kernel is not None:
            explored = cv2.morphologyEx(explored, cv2.MORPH_CLOSE, close_kernel)
        obstacle = band >= mcfg.obstacle_threshold

        view = self.grid[:, r0:r1, c0:c1]
        np.maximum(view[OBSTACLE], obstacle, out=view[OBSTACLE])
        np.maximum(view[EXPLORED], explored, out=view[EXPLORED])
        if semantic is not None:
            sem = semantic[keep][in_band]
            band_flat = flat[in_band]
            per_class = self._semantic_slices(sem, band_flat, h * w)
            per_class = np.clip(per_class / np.float32(mcfg.obstacle_threshold), 0.0, 1.0).reshape(-1, h, w)
            np.maximum(view[NUM_BASE_CHANNELS:], per_class, out=view[NUM_BASE_CHANNELS:])
        return window

    def _semantic_slices(self, sem: np.ndarray, flat: np.ndarray, area: int) -> np.ndarray:
        s = self.num_semantic
        if sem.ndim == 1:  # integer labels
            labelled = sem >= 0
            counts = np.bincount(sem[labelled] * area + flat[labelled], minlength=s * area)
            return counts.astype(np.float32).reshape(s, area)
        return np.stack([np.bincount(flat, weights=sem[:, k], minlength=area) for k in range(s)]).astype(np.float32)


def _closing_kernel(row_spacing_cells: float) -> np.ndarray | None:
    # an empty run between two hit rows is at most ceil(spacing) - 1 cells; a kernel of radius r bridges 2r
    empty_run = max(0, math.ceil(row_spacing_cells) - 1)
    radius = min(_MAX_CLOSE_RADIUS, math.ceil(empty_run / 2))
    if radius <= 0:
        return None
    return cv2.getStructuringElement(cv2.MORPH_RECT, (2 * radius + 1, 2 * radius + 1))
