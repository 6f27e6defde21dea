import math

import cv2
import numpy as np
import pytest
from goalvlm.config import GoalVLMConfig
from goalvlm.geometry import CameraIntrinsics, MapFrame, body_to_world, world_to_body
from goalvlm.mapping import EXPLORED, NUM_BASE_CHANNELS, OBSTACLE, VISITED, SemanticMap
from goalvlm.synthetic import Box, floor_depth, render_depth


@pytest.fixture
def cfg() -> GoalVLMConfig:
    return GoalVLMConfig()


@pytest.fixture
def intr(cfg) -> CameraIntrinsics:
    return CameraIntrinsics.from_config(cfg.camera)


def _dilate(mask: np.ndarray, cells: int = 1) -> np.ndarray:
    k = 2 * cells + 1
    return cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)


def _cell_centres_body(frame: MapFrame, pose):
    rows, cols = np.mgrid[0 : frame.size_cells, 0 : frame.size_cells]
    x, y = frame.cell_to_world(rows, cols)
    return world_to_body(np.stack([x, y, np.zeros_like(x)], axis=-1), pose)


def test_renderer_wall_depth_is_exact(cfg, intr):
    # the synthetic renderer the other tests rely on: a wall 3 m ahead reads 3 m on every pixel that sees it
    depth, ids = render_depth(intr, (0.0, 0.0, 0.0), 1.31, [Box(3.0, -5, 3.1, 5, 0.0, 2.5)])
    assert ids[int(intr.cy), int(intr.cx)] == 1
    np.testing.assert_allclose(depth[ids == 1], 3.0, atol=1e-5)
    # and the floor pixel of row v lies at depth h f_z / (v - c_y)
    floor = floor_depth(intr, 1.31)
    v = intr.height - 1
    assert floor[v, 10] == pytest.approx(1.31 * intr.fz / (v - intr.cy), rel=1e-5)


@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.0), (0.4, -0.3, 0.7), (-1.2, 2.0, -2.4)])
def test_flat_floor_no_obstacles_and_explored_cone(cfg, intr, pose):
    smap = SemanticMap(cfg)
    smap.update(floor_depth(intr, cfg.camera.height_m), pose, intr)
    assert not smap.obstacle_mask().any()

    # the analytic footprint of the floor seen by the 160 x 120 frame: from the ground distance of the lowest row
    # to that of the farthest row within the max depth (rows are 4 cells apart there), clipped by the vision
    # range, within the horizontal field of view of the outermost pixel centres
    body = _cell_centres_body(smap.frame, pose)
    fwd, left = body[..., 0], body[..., 1]
    h = cfg.camera.height_m
    near = h * intr.fz / (intr.height - 1 - intr.cy)
    far = h * intr.fz / (math.ceil(intr.cy + h * intr.fz / cfg.camera.max_depth_m) - intr.cy)
    assert 4.7 < far <= cfg.camera.max_depth_m
    half_width = (intr.width - 1) / 2.0 / intr.fx
    expected = (fwd >= near) & (fwd <= far) & (np.abs(left) <= fwd * half_width)
    expected &= np.hypot(fwd, left) <= cfg.mapping.vision_range_m
    explored = smap.explored_mask()
    assert expected.sum() > 1000
    assert not (explored & ~_dilate(expected)).any(), "explored cells outside the floor footprint"
    # completeness: where the vision-range arc cuts between two far rows (0.21 m apart) no pixel centre can
    # reach, so the arc side is checked one row spacing short of the range
    far_row = intr.cy + h * intr.fz / far
    row_spacing = h * intr.fz / (far_row - 1 - intr.cy) - far  # ground distance to the next row up
    inner = expected & (np.hypot(fwd, left) <= cfg.mapping.vision_range_m - row_spacing)
    assert 0.15 < row_spacing < 0.25
    assert not (inner & ~_dilate(explored)).any(), "floor footprint cells left unexplored (gaps)"

    # depth of the cone: nearest and farthest explored cells within one cell of the analytic range
    dist = np.hypot(fwd, left)[explored]
    res = cfg.mapping.resolution_m
    assert dist.min() == pytest.approx(near, abs=1.5 * res)
    farthest = min(cfg.mapping.vision_range_m, math.hypot(far, far * half_width))
    assert dist.max() == pytest.approx(farthest, abs=1.5 * res)
    assert fwd[explored].max() == pytest.approx(far, abs=1.5 * res)


@pytest.mark.parametrize(
    "pose",
    [(0.0, 0.0, 0.0), (1.0, -0.5, math.pi / 2), (-0.7, 0.3, math.pi), (2.0, 1.0, -math.pi / 2)],
)
def test_wall_at_known_distance_lands_in_right_cells(cfg, intr, pose):
    distance = 3.0
    x0, y0, th = pose
    ax, ay = round(math.cos(th)), round(math.sin(th))  # axis-aligned headings
    wall_x, wall_y = x0 + ax * distance, y0 + ay * distance
    if ax:  # wall is the plane x = wall_x, thickness going away from the agent
        box = Box(wall_x, y0 - 4, wall_x + 0.1 * ax, y0 + 4, 0.0, 2.5)
    else:
        box = Box(x0 - 4, wall_y, x0 + 4, wall_y + 0.1 * ay, 0.0, 2.5)
    depth, ids = render_depth(intr, pose, cfg.camera.height_m, [box])
    smap = SemanticMap(cfg)
    smap.update(depth, pose, intr)
    obstacle = smap.obstacle_mask()
    rows, cols = np.nonzero(obstacle)
    frame = smap.frame
    # the near face's cell line (nudged 1 mm into the wall so the boundary cell is the wall's own)
    face_row, face_col = frame.world_to_cell(wall_x + 1e-3 * ax, wall_y + 1e-3 * ay)
    if ax:
        assert np.all(np.abs(cols - face_col) <= 1)
        lateral = frame.cell_to_world(rows, cols)[1] - y0
    else:
        assert np.all(np.abs(rows - face_row) <= 1)
        lateral = frame.cell_to_world(rows, cols)[0] - x0
    # the whole visible width of the wall is mapped: +- D tan(hfov / 2)
    half = distance * math.tan(intr.hfov_rad / 2)
    assert lateral.min() == pytest.approx(-half, abs=0.1)
    assert lateral.max() == pytest.approx(half, abs=0.1)
    assert obstacle.sum() >= 0.9 * (2 * half / cfg.mapping.resolution_m)
    # nothing explored beyond the wall
    body = _cell_centres_body(frame, pose)
    assert not (smap.explored_mask() & (body[..., 0] > distance + 2 * cfg.mapping.resolution_m)).any()


@pytest.mark.parametrize(
    ("pose", "bearing_deg", "distance"),
    [((0.0, 0.0, 0.3), 10.0, 2.5), ((1.0, 2.0, 2.0), -15.0, 3.5), ((-2.0, -1.0, -2.5), 5.0, 4.2)],
)
def test_pillar_at_known_bearing(cfg, intr, pose, bearing_deg, distance):
    # a 20 cm square pillar whose centre is at a known range and bearing from the agent
    centre = body_to_world(
        np.array([distance * math.cos(math.radians(bearing_deg)), distance * math.sin(math.radians(bearing_deg)), 0]),
        pose,
    )
    box = Box(centre[0] - 0.1, centre[1] - 0.1, centre[0] + 0.1, centre[1] + 0.1, 0.0, 1.5)
    depth, ids = render_depth(intr, pose, cfg.camera.height_m, [box])
    assert (ids == 1).sum() > 20
    smap = SemanticMap(cfg)
    smap.update(depth, pose, intr)
    footprint = np.zeros(smap.frame.shape, bool)
    r0, c0 = smap.frame.world_to_cell(box.lo[0], box.lo[1])
    r1, c1 = smap.frame.world_to_cell(box.hi[0], box.hi[1])
    footprint[r0 : r1 + 1, c0 : c1 + 1] = True
    obstacle = smap.obstacle_mask()
    assert obstacle.sum() >= 3
    assert not (obstacle & ~_dilate(footprint)).any()


def test_portrait_sensor_dual_focal_regression(cfg):
    """The paper's finding: 360 x 640 portrait frames processed at 160 x 120 need f_x != f_z."""
    true_intr = CameraIntrinsics.from_config(cfg.camera)
    wrong_intr = CameraIntrinsics.single_focal(cfg.camera)
    assert wrong_intr.fz == wrong_intr.fx != true_intr.fz
    # the floor as the real (non-uniformly resized) camera sees it
    depth = floor_depth(true_intr, cfg.camera.height_m)
    pose = (0.0, 0.0, 0.4)

    correct = SemanticMap(cfg)
    correct.update(depth, pose, true_intr)
    assert correct.explored_mask().sum() > 1000
    assert correct.obstacle_mask().sum() == 0

    contaminated = SemanticMap(cfg)
    contaminated.update(depth, pose, wrong_intr)
    # with f_z too large every floor point is lifted to h (1 - f_z/f_x) ~ 0.76 m: inside the obstacle band
    assert contaminated.obstacle_mask().sum() > 0.5 * contaminated.explored_mask().sum()


def test_invalid_depth_is_ignored_and_bad_input_raises(cfg, intr):
    rng = np.random.default_rng(0)
    depth = floor_depth(intr, cfg.camera.height_m)
    reference = SemanticMap(cfg)
    reference.update(depth, (0.0, 0.0, 0.0), intr)

    noisy = depth.copy()
    upper = np.zeros_like(noisy, dtype=bool)
    upper[: intr.height // 2] = True  # pixels above the horizon see no floor: give them garbage
    garbage = rng.choice(np.array([0.0, np.nan, np.inf, -np.inf, -1.0, 0.2, 50.0], np.float32), size=noisy.shape)
    noisy[upper] = garbage[upper]
    smap = SemanticMap(cfg)
    smap.update(noisy, (0.0, 0.0, 0.0), intr)
    np.testing.assert_array_equal(smap.grid, reference.grid)

    empty = SemanticMap(cfg)
    empty.update(np.zeros_like(depth), (0.0, 0.0, 0.0), intr)
    assert not empty.grid.any()

    with pytest.raises(ValueError):
        smap.update(depth[:-1], (0.0, 0.0, 0.0), intr)
    with pytest.raises(ValueError):
        smap.update(depth, (0.0, float("nan"), 0.0), intr)
    with pytest.raises(ValueError):
        smap.update(depth, (0.0, 0.0), intr)


def test_update_touches_only_the_returned_window_and_merges_by_max(cfg, intr):
    boxes = [Box(2.5, -3, 2.6, 3, 0, 2.5)]
    depth, _ = render_depth(intr, (0.0, 0.0, 0.0), cfg.camera.height_m, boxes)
    smap = SemanticMap(cfg)
    smap.update(depth, (0.0, 0.0, 0.0), intr)
    before = smap.grid.copy()
    depth2, _ = render_depth(intr, (5.0, 5.0, 1.0), cfg.camera.height_m, boxes)
    r0, r1, c0, c1 = smap.update(depth2, (5.0, 5.0, 1.0), intr)
    outside = np.ones(smap.grid.shape[1:], bool)
    outside[r0:r1, c0:c1] = False
    np.testing.assert_array_equal(smap.grid[:, outside], before[:, outside])
    assert np.all(smap.grid >= before)  # max merge never forgets
    assert set(np.unique(smap.grid)) <= {0.0, 1.0}


def test_semantic_channels_labels_and_weights():
    cfg = GoalVLMConfig(mapping={"num_semantic_channels": 2})
    intr = CameraIntrinsics.from_config(cfg.camera)
    boxes = [Box(2.0, -0.3, 2.4, 0.3, 0.0, 0.9), Box(3.5, 0.8, 3.9, 1.4, 0.0, 1.2)]
    pose = (0.0, 0.0, 0.0)
    depth, ids = render_depth(intr, pose, cfg.camera.height_m, boxes)
    labels = np.where(ids >= 1, ids - 1, -1)
    smap = SemanticMap(cfg)
    assert smap.grid.shape == (NUM_BASE_CHANNELS + 2, 480, 480)
    smap.update(depth, pose, intr, semantic=labels)
    for k, box in enumerate(boxes):
        footprint = np.zeros(smap.frame.shape, bool)
        r0, c0 = smap.frame.world_to_cell(box.lo[0], box.lo[1])
        r1, c1 = smap.frame.world_to_cell(box.hi[0], box.hi[1])
        footprint[r0 : r1 + 1, c0 : c1 + 1] = True
        sem = smap.semantic_mask(k)
        assert sem.sum() > 3
        assert not (sem & ~_dilate(footprint)).any()
        assert (sem & smap.obstacle_mask()).sum() == sem.sum()
    # per-pixel weights give the same channels as one-hot labels
    onehot = np.stack([labels == 0, labels == 1], axis=-1).astype(np.float32)
    weighted = SemanticMap(cfg)
    weighted.update(depth, pose, intr, semantic=onehot)
    np.testing.assert_array_equal(weighted.grid, smap.grid)
    with pytest.raises(ValueError):
        smap.update(depth, pose, intr, semantic=np.full(depth.shape, 5))
    with pytest.raises(ValueError):
        SemanticMap(GoalVLMConfig()).update(depth, pose, intr, semantic=labels)


def test_the_visited_footprint_is_the_whole_map_disc_anywhere_even_across_the_map_edge(cfg):
    smap = SemanticMap(cfg)
    n, res = smap.frame.size_cells, cfg.mapping.resolution_m
    radius = round(cfg.planning.agent_radius_m / res)
    for row, col in [(240, 240), (0, 0), (2, n - 1), (n - 2, 100), (-2, 50), (n + 1, n + 1), (-40, -40)]:
        smap.grid[:] = 0.0
        x, y = smap.frame.cell_to_world(row, col)
        smap.mark_visited((float(x), float(y), 0.0))
        disc = np.zeros((n, n), np.uint8)
        cv2.circle(disc, (col, row), radius, 1, thickness=-1)
        assert np.array_equal(smap.visited_mask(), disc.astype(bool)), (row, col)
        assert np.array_equal(smap.grid[EXPLORED] > 0.5, disc.astype(bool))


def test_visited_copy_and_fuse(cfg, intr):
    a = SemanticMap(cfg)
    a.mark_visited((1.0, -1.0, 0.0))
    visited = a.visited_mask()
    rows, cols = np.nonzero(visited)
    centre_r, centre_c = a.frame.world_to_cell(1.0, -1.0)
    radius_cells = cfg.planning.agent_radius_m / cfg.mapping.resolution_m
    assert np.all(np.hypot(rows - centre_r, cols - centre_c) <= radius_cells + 0.5)
    assert visited[centre_r, centre_c] and visited.sum() >= 9
    assert np.all(a.grid[EXPLORED][visited] == 1.0)

    b = a.copy()
    b.update(floor_depth(intr, cfg.camera.height_m), (0.0, 0.0, 0.0), intr)
    assert not a.grid[EXPLORED][~visited].any(), "copy must not share the grid"
    c = SemanticMap(cfg)
    c.grid[OBSTACLE, 10, 10] = 1.0
    c.fuse(b)
    assert c.grid[OBSTACLE, 10, 10] == 1.0 and c.visited_mask().sum() == visited.sum()
    np.testing.assert_array_equal(c.grid[VISITED], b.grid[VISITED])
    with pytest.raises(ValueError):
        c.fuse(np.zeros((3, 10, 10), np.float32))


def test_agent_near_or_outside_the_map_edge(cfg, intr):
    depth = floor_depth(intr, cfg.camera.height_m)
    smap = SemanticMap(cfg)
    half = cfg.mapping.map_size_cells * cfg.mapping.resolution_m / 2
    r0, r1, c0, c1 = smap.update(depth, (half - 3.0, 0.0, 0.0), intr)  # the cone runs off the map
    assert c1 == cfg.mapping.map_size_cells and smap.explored_mask().any()
    assert smap.update(depth, (half + 20.0, 0.0, 0.0), intr) == (0, 0, 0, 0)


def test_synthetic_demo_writes_maps_and_confirms_the_goal(tmp_path):
    from goalvlm.synthetic_demo import main

    assert main(["--out", str(tmp_path)]) == 0
    import json

    summary = json.loads((tmp_path / "summary.json").read_text())
    for name in ("obstacle", "explored", "value_map", "map"):
        img = cv2.imread(str(tmp_path / f"{name}.png"))
        assert img is not None and img.shape[0] > 100 and img.std() > 0
    assert summary["goal_confirmed"] and summary["goal_error_m"] < 0.5
    assert summary["explored_m2"] > 20
