import math

import numpy as np
import pytest
from goalvlm.config import GoalVLMConfig
from goalvlm.geometry import CameraIntrinsics, MapFrame, world_to_body
from goalvlm.synthetic import Box, floor_depth, render_depth
from goalvlm.value_map import ValueMap


@pytest.fixture
def cfg() -> GoalVLMConfig:
    return GoalVLMConfig()


@pytest.fixture
def intr(cfg) -> CameraIntrinsics:
    return CameraIntrinsics.from_config(cfg.camera)


@pytest.fixture
def frame(cfg) -> MapFrame:
    return MapFrame.from_config(cfg.mapping)


def _body_of_cells(frame: MapFrame, pose):
    rows, cols = np.mgrid[0 : frame.size_cells, 0 : frame.size_cells]
    x, y = frame.cell_to_world(rows, cols)
    b = world_to_body(np.stack([x, y, np.zeros_like(x)], axis=-1), pose)
    return b[..., 0], b[..., 1]


def test_prior_and_exact_update_rule(cfg, intr, frame):
    vmap = ValueMap(cfg, frame)
    assert vmap.mean.dtype == np.float32 and np.all(vmap.mean == 0.5) and np.all(vmap.variance == 0.5)
    pose = (0.0, 0.0, 0.0)
    depth = floor_depth(intr, cfg.camera.height_m)
    (r0, r1, c0, c1), weights = vmap.visible_cone(depth, pose, intr)
    vmap.update(0.9, depth, pose, intr)
    # one cell on the optical axis, 3 m ahead: the documented precision-weighted rule, by hand
    row, col = frame.world_to_cell(3.0, 0.0)
    m = float(weights[row - r0, col - c0])
    assert m > 0.99
    var = 1.0 / (1.0 / 0.5 + m / cfg.value_map.observation_variance)
    mean = var * (0.5 / 0.5 + m / cfg.value_map.observation_variance * 0.9)
    assert vmap.variance[row, col] == pytest.approx(var, rel=1e-5)
    assert vmap.mean[row, col] == pytest.approx(mean, rel=1e-5)


def test_repeated_observations_converge_and_unobserved_keep_prior(cfg, intr, frame):
    vmap = ValueMap(cfg, frame)
    pose = (1.0, -1.0, 0.5)
    depth = floor_depth(intr, cfg.camera.height_m)
    for _ in range(60):
        vmap.update(0.85, depth, pose, intr)
    window, weights = vmap.visible_cone(depth, pose, intr)
    r0, r1, c0, c1 = window
    seen = np.zeros(frame.shape, bool)
    seen[r0:r1, c0:c1] = weights > 0.2
    assert seen.sum() > 2000
    np.testing.assert_allclose(vmap.mean[seen], 0.85, atol=0.02)
    assert np.all(vmap.variance[seen] < 0.02)
    unseen = np.ones(frame.shape, bool)
    unseen[r0:r1, c0:c1] = weights == 0
    assert unseen.sum() > 0.9 * unseen.size
    assert np.all(vmap.mean[unseen] == 0.5) and np.all(vmap.variance[unseen] == 0.5)
    # behind the agent nothing changed
    fwd, _ = _body_of_cells(frame, pose)
    assert np.all(vmap.mean[fwd < -0.1] == 0.5)


def test_cone_shape_falloff_and_occlusion(cfg, intr, frame):
    vmap = ValueMap(cfg, frame)
    pose = (0.0, 0.0, 0.0)
    wall = Box(2.0, -4, 2.1, 4, 0.0, 2.5)
    depth, _ = render_depth(intr, pose, cfg.camera.height_m, [wall])
    (r0, r1, c0, c1), weights = vmap.visible_cone(depth, pose, intr)
    full = np.zeros(frame.shape, np.float32)
    full[r0:r1, c0:c1] = weights
    fwd, left = _body_of_cells(frame, pose)
    bearing = np.degrees(np.arctan2(left, fwd))
    res = cfg.mapping.resolution_m
    assert np.all(full[fwd > 2.0 + 2 * res] == 0), "the cone must stop at the wall"
    assert np.all(full[np.abs(bearing) > 21.0 + 3.0] == 0), "the cone must stay inside the field of view"
    inside = (fwd > 0.5) & (fwd < 1.9) & (np.abs(bearing) < 19.0)
    assert np.all(full[inside] > 0)
    # weights fall off from the optical axis: cos^2 of the normalised angle
    row, col = frame.world_to_cell(1.5, 0.0)
    assert full[row, col] == pytest.approx(1.0, abs=0.01)
    for angle in (8.0, 15.0):
        r, c = frame.world_to_cell(1.5 * math.cos(math.radians(angle)), 1.5 * math.sin(math.radians(angle)))
        x, y = frame.cell_to_world(r, c)
        alpha = math.atan2(y, x)
        expected = math.cos(alpha / (intr.hfov_rad / 2) * math.pi / 2) ** 2
        assert full[r, c] == pytest.approx(expected, abs=1e-4)
    r8, c8 = frame.world_to_cell(1.5 * math.cos(math.radians(8)), 1.5 * math.sin(math.radians(8)))
    r15, c15 = frame.world_to_cell(1.5 * math.cos(math.radians(15)), 1.5 * math.sin(math.radians(15)))
    assert full[row, col] > full[r8, c8] > full[r15, c15] > 0


def test_obstacle_map_occludes_when_depth_sees_through(cfg, intr, frame):
    # open space: every pixel is beyond the max depth, so the depth cone reaches the vision range ...
    vmap = ValueMap(cfg, frame)
    pose = (0.0, 0.0, 0.0)
    depth = np.full((intr.height, intr.width), 8.0, np.float32)
    _, open_weights = vmap.visible_cone(depth, pose, intr)
    (r0, r1, c0, c1), weights = vmap.visible_cone(depth, pose, intr)
    fwd, left = _body_of_cells(frame, pose)
    far_axis = frame.world_to_cell(4.5, 0.0)
    assert open_weights[far_axis[0] - r0, far_axis[1] - c0] > 0.9
    # ... unless the map knows an obstacle on the way: the cells behind a mapped pillar are not seen
    obstacle = np.zeros(frame.shape, bool)
    pr, pc = frame.world_to_cell(2.0, 0.0)
    obstacle[pr - 2 : pr + 3, pc - 2 : pc + 3] = True
    _, blocked = vmap.visible_cone(depth, pose, intr, obstacle)
    assert blocked[far_axis[0] - r0, far_axis[1] - c0] == 0
    assert blocked[pr - r0, pc - 2 - c0] > 0  # the pillar's own face is seen
    side = frame.world_to_cell(4.0, 1.0)
    assert blocked[side[0] - r0, side[1] - c0] > 0  # beside the shadow the view goes on


def test_one_frames_view_rays_serve_cones_against_different_obstacle_maps(cfg, intr, frame):
    # perceive() computes the rays once and asks for two cones (obstacle map, tall obstacles): each must be
    # exactly the cone computed from the depth image alone
    vmap = ValueMap(cfg, frame)
    pose = (0.3, -0.2, 0.4)
    depth = np.random.default_rng(3).uniform(0.5, 7.0, (intr.height, intr.width)).astype(np.float32)
    depth[:5] = np.nan
    obstacles = [None, np.zeros(frame.shape, bool), np.zeros(frame.shape, bool)]
    pr, pc = frame.world_to_cell(1.8, 0.6)
    obstacles[2][pr - 3 : pr + 3, pc - 3 : pc + 3] = True
    rays = vmap.view_rays(depth, pose, intr)
    for obstacle in obstacles:
        window, direct = vmap.visible_cone(depth, pose, intr, obstacle)
        shared_window, shared = vmap.cone(rays, obstacle)
        assert shared_window == window and np.array_equal(shared, direct)
    assert not np.array_equal(vmap.cone(rays, obstacles[2])[1], vmap.cone(rays, obstacles[1])[1])


def test_ucb_prefers_unexplored_at_equal_mean(cfg, intr, frame):
    vmap = ValueMap(cfg, frame)
    pose = (0.0, 0.0, 0.0)
    for _ in range(5):
        vmap.update(0.5, floor_depth(intr, cfg.camera.height_m), pose, intr)
    seen = frame.world_to_cell(3.0, 0.0)
    unseen = frame.world_to_cell(-3.0, 0.0)
    assert vmap.mean[seen] == pytest.approx(0.5) and vmap.mean[unseen] == 0.5
    ucb = vmap.ucb()
    assert ucb[unseen] == pytest.approx(0.5 + 1.7 * math.sqrt(0.5))
    assert ucb[seen] < ucb[unseen]
    scores = vmap.score_points([seen, unseen])
    np.testing.assert_allclose(scores, [0.0, 1.0])


def test_score_points_median_within_radius_and_minmax(cfg, frame):
    vmap = ValueMap(cfg, frame)
    vmap.variance[:] = 0.0  # UCB == mean, to read the medians directly
    vmap.mean[:, :240] = 0.2
    vmap.mean[:, 240:] = 0.8
    vmap.mean[100, 100] = 1.0  # one outlier cell: the median ignores it
    raw = vmap.raw_scores(np.array([[100, 100], [300, 300], [200, 240], [50, 200]]))
    np.testing.assert_allclose(raw, [0.2, 0.8, 0.8, 0.2], atol=1e-6)
    # a point on the boundary takes the median of a disc that is half 0.2 and (just over) half 0.8
    scores = vmap.score_points([(100, 100), (300, 300), (200, 230)])
    np.testing.assert_allclose(scores, [0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(vmap.score_points([(10, 10)]), [1.0])
    assert vmap.score_points([]).shape == (0,)
    near_edge = vmap.raw_scores([(0, 479)])
    assert near_edge[0] == pytest.approx(0.8)
    with pytest.raises(ValueError):
        vmap.score_points([(500, 3)])


def test_bad_input_and_no_information(cfg, intr, frame):
    vmap = ValueMap(cfg, frame)
    depth = floor_depth(intr, cfg.camera.height_m)
    with pytest.raises(ValueError):
        vmap.update(1.5, depth, (0.0, 0.0, 0.0), intr)
    with pytest.raises(ValueError):
        vmap.update(float("nan"), depth, (0.0, 0.0, 0.0), intr)
    with pytest.raises(ValueError):
        vmap.update(0.5, depth[:10], (0.0, 0.0, 0.0), intr)
    with pytest.raises(ValueError):
        vmap.update(0.5, depth, (0.0, 0.0, 0.0), intr, np.zeros((3, 3), bool))
    # no valid depth: nothing is seen, nothing changes
    vmap.update(1.0, np.zeros_like(depth), (0.0, 0.0, 0.0), intr)
    vmap.update(1.0, np.full_like(depth, np.nan), (0.0, 0.0, 0.0), intr)
    assert np.all(vmap.mean == 0.5) and np.all(vmap.variance == 0.5)
    vmap.update(1.0, depth, (100.0, 0.0, 0.0), intr)  # off the map
    assert np.all(vmap.mean == 0.5)
    vmap.update(1.0, depth, (0.0, 0.0, 0.0), intr)
    vmap.reset()
    assert np.all(vmap.mean == 0.5) and np.all(vmap.variance == 0.5)


def test_prior_normalisation_keeps_small_spreads_small(cfg, intr, frame):
    # min-max stretches a 0.01 spread to 0..1; divided by the prior UCB it stays a 0.01-sized difference
    vmap = ValueMap(cfg, frame)
    pose = (0.0, 0.0, 0.0)
    depth = np.full((intr.height, intr.width), 3.0, np.float32)
    vmap.update(0.52, depth, pose, intr)
    seen, unseen = frame.world_to_cell(1.5, 0.0), frame.world_to_cell(-3.0, 0.0)
    cells = np.array([seen, unseen])
    assert vmap.score_points(cells).tolist() == [0.0, 1.0]
    prior = ValueMap(cfg.model_copy(update={"value_map": cfg.value_map.model_copy(
        update={"score_normalisation": "prior"})}), frame)
    prior.mean[:], prior.variance[:] = vmap.mean, vmap.variance
    scores = prior.score_points(cells)
    prior_ucb = cfg.value_map.prior_mean + cfg.value_map.ucb_beta * math.sqrt(cfg.value_map.prior_variance)
    assert scores[1] == pytest.approx(1.0) and 0.0 < scores[0] < 1.0
    assert scores[0] == pytest.approx(prior.raw_scores(cells)[0] / prior_ucb)


def test_mean_statistic_scores_what_was_seen_not_how_much_is_unseen(cfg, intr, frame):
    # a frontier half in a goal-like room that was seen, and one at the edge of a room seen as unlikely:
    # UCB prefers whichever disc holds more unseen cells, the mean statistic the goal-like room
    mean_cfg = cfg.model_copy(update={"value_map": cfg.value_map.model_copy(update={"score_statistic": "mean"})})
    vmap = ValueMap(mean_cfg, frame)
    depth = np.full((intr.height, intr.width), 3.0, np.float32)
    for _ in range(3):
        vmap.update(0.9, depth, (0.0, 0.0, 0.0), intr)
        vmap.update(0.1, depth, (0.0, 0.0, math.pi), intr)
    likely = frame.world_to_cell(2.0, 0.0)
    unlikely = frame.world_to_cell(-2.0, 0.0)
    nothing_seen = frame.world_to_cell(0.0, 8.0)
    raw = vmap.raw_scores([likely, unlikely, nothing_seen])
    assert raw[0] > 0.8 and raw[1] < 0.2
    assert raw[2] == pytest.approx(cfg.value_map.prior_mean)  # nothing seen there: the prior, not NaN
    # the UCB of the same map ranks the two seen places the same way but the unseen one first
    ucb = ValueMap(cfg, frame)
    ucb.mean[:], ucb.variance[:] = vmap.mean, vmap.variance
    assert np.argmax(ucb.raw_scores([likely, unlikely, nothing_seen])) == 2
    assert np.argmax(raw) == 0
    np.testing.assert_allclose(vmap.score_points([likely, unlikely]), [1.0, 0.0])
    prior_norm = ValueMap(mean_cfg.model_copy(update={"value_map": mean_cfg.value_map.model_copy(
        update={"score_normalisation": "prior"})}), frame)
    prior_norm.mean[:], prior_norm.variance[:] = vmap.mean, vmap.variance
    np.testing.assert_allclose(prior_norm.score_points([likely, unlikely]), raw[:2], rtol=1e-6)
