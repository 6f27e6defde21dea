import math

import cv2
import numpy as np
import pytest
from goalvlm.config import GoalVLMConfig
from goalvlm.geometry import CameraIntrinsics, body_to_world
from goalvlm.goal_projector import (
    REJECT_BEHIND_WALL,
    REJECT_NO_DEPTH,
    GoalObservation,
    GoalProjector,
    _median_surface,
)
from goalvlm.mapping import SemanticMap
from goalvlm.synthetic import Box, render_depth


@pytest.fixture
def cfg() -> GoalVLMConfig:
    return GoalVLMConfig()


@pytest.fixture
def intr(cfg) -> CameraIntrinsics:
    return CameraIntrinsics.from_config(cfg.camera)


def _panel_scene(pose, distance=2.5, bearing_deg=5.0):
    """A 60 cm panel facing the agent's heading direction (world-aligned), and a far wall behind it."""
    c = body_to_world(
        np.array([distance * math.cos(math.radians(bearing_deg)), distance * math.sin(math.radians(bearing_deg)), 0]),
        pose,
    )
    panel = Box(c[0], c[1] - 0.3, c[0] + 0.02, c[1] + 0.3, 0.5, 1.1)
    back = Box(c[0] + 2.0, c[1] - 6, c[0] + 2.1, c[1] + 6, 0.0, 3.0)
    return panel, back, (float(c[0]), float(c[1]))


def test_centroid_within_10cm_despite_mask_bleeding(cfg, intr):
    pose = (0.5, -0.2, 0.0)
    panel, back, face_centre = _panel_scene(pose)
    depth, ids = render_depth(intr, pose, cfg.camera.height_m, [panel, back])
    mask = ids == 1
    assert mask.sum() > 200
    # a sloppy segmenter: the mask spills 4 px around the object onto the far wall and the floor
    bleeding = cv2.dilate(mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert ((bleeding & ~mask).sum()) > 0.3 * mask.sum()

    projector = GoalProjector(cfg, SemanticMap(cfg).frame)
    obs = projector.project(bleeding, depth, pose, intr)
    assert obs is not None and obs.accepted
    assert math.dist(obs.centroid_world, face_centre) < 0.10
    assert obs.n_inliers == pytest.approx(mask.sum(), rel=0.05)  # the spill was rejected
    # the naive mean of every masked pixel would miss the object by far more than 10 cm
    from goalvlm.geometry import depth_to_world

    naive = depth_to_world(depth, intr, pose, cfg.camera.height_m)[bleeding & (depth > 0)]
    assert math.dist(naive[:, :2].mean(axis=0), face_centre) > 0.2

    # goal cells lie on the panel's footprint (within one cell) and hold the centroid's cell
    rows, cols = obs.cells
    x, y = projector.frame.cell_to_world(rows, cols)
    res = cfg.mapping.resolution_m
    assert np.all((x >= panel.lo[0] - res) & (x <= panel.hi[0] + res))
    assert np.all((y >= panel.lo[1] - res) & (y <= panel.hi[1] + res))
    assert obs.centroid_cell == projector.frame.pose_to_cell((*face_centre, 0.0)) or math.dist(
        projector.frame.cell_to_world(*obs.centroid_cell), face_centre
    ) < 1.5 * res


@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.0), (1.0, 2.0, 1.2), (-2.0, 0.5, -2.8)])
def test_centroid_for_several_poses(cfg, intr, pose):
    panel, back, face_centre = _panel_scene((pose[0], pose[1], 0.0), distance=3.0, bearing_deg=0.0)
    # turn the agent to look at the panel from its pose
    heading = math.atan2(face_centre[1] - pose[1], face_centre[0] - pose[0])
    view = (pose[0], pose[1], heading)
    depth, ids = render_depth(intr, view, cfg.camera.height_m, [panel, back])
    obs = GoalProjector(cfg, SemanticMap(cfg).frame).project(ids == 1, depth, view, intr)
    assert obs is not None and obs.accepted
    assert math.dist(obs.centroid_world, face_centre) < 0.10


def _mirror_scene(cfg, intr, pose):
    """A mapped wall 2 m ahead with a 'mirror' patch on it whose depth reads 2 m farther (a reflection)."""
    wall = Box(pose[0] + 2.0, pose[1] - 4, pose[0] + 2.1, pose[1] + 4, 0.0, 2.5)
    depth, ids = render_depth(intr, pose, cfg.camera.height_m, [wall])
    smap = SemanticMap(cfg)
    smap.update(depth, pose, intr)
    assert smap.obstacle_mask().sum() >= 30  # the 1.5 m of wall in view
    mirror = np.zeros(depth.shape, bool)
    mirror[30:60, 60:100] = True
    assert np.all(ids[mirror] == 1)
    reflected = depth.copy()
    reflected[mirror] += 2.0
    return smap, mirror, reflected, depth


def test_mask_behind_a_mapped_wall_is_rejected(cfg, intr):
    pose = (0.3, -0.4, 0.0)
    smap, mirror, reflected, _ = _mirror_scene(cfg, intr, pose)
    projector = GoalProjector(cfg, smap.frame)
    obs = projector.project(mirror, reflected, pose, intr, smap.obstacle_mask())
    assert obs is not None and not obs.accepted
    assert obs.rejected_reason == REJECT_BEHIND_WALL
    assert obs.n_blocked > 0
    # the same reflection without a map to check against would be taken at face value, 2 m behind the wall
    blind = projector.project(mirror, reflected, pose, intr, None)
    assert blind.accepted and blind.centroid_world[0] > pose[0] + 3.5
    # and a rejected observation never confirms a goal
    assert projector.observe(0.9, obs) is None and projector.observe(0.9, obs) is None


def test_objects_in_front_of_or_against_a_wall_are_not_rejected(cfg, intr):
    pose = (0.0, 0.0, 0.0)
    wall = Box(3.0, -4, 3.1, 4, 0.0, 2.5)
    cabinet = Box(2.6, -0.3, 3.0, 0.3, 0.0, 1.0)  # touching the wall, itself mapped as an obstacle
    chair = Box(1.8, 0.5, 2.2, 0.9, 0.0, 0.9)
    depth, ids = render_depth(intr, pose, cfg.camera.height_m, [wall, cabinet, chair])
    smap = SemanticMap(cfg)
    smap.update(depth, pose, intr)
    projector = GoalProjector(cfg, smap.frame)
    for index, box in ((2, cabinet), (3, chair)):
        obs = projector.project(ids == index, depth, pose, intr, smap.obstacle_mask())
        assert obs is not None and obs.accepted, obs
        assert obs.n_blocked == 0
        assert box.lo[1] - 0.05 <= obs.centroid_world[1] <= box.hi[1] + 0.05


def test_empty_invalid_and_malformed_inputs(cfg, intr):
    pose = (0.0, 0.0, 0.0)
    depth, ids = render_depth(intr, pose, cfg.camera.height_m, [Box(2.0, -1, 2.1, 1, 0, 2)])
    projector = GoalProjector(cfg, SemanticMap(cfg).frame)
    assert projector.project(np.zeros(depth.shape, bool), depth, pose, intr) is None
    sky = np.zeros(depth.shape, bool)
    sky[:5] = True
    holes = depth.copy()
    holes[:5] = np.nan
    obs = projector.project(sky, holes, pose, intr)
    assert obs.rejected_reason == REJECT_NO_DEPTH and obs.n_mask_pixels == sky.sum()
    with pytest.raises(ValueError):
        projector.project(ids == 1, depth[:-1], pose, intr)
    with pytest.raises(ValueError):
        projector.project((ids == 1).astype(np.uint8), depth, pose, intr)
    with pytest.raises(ValueError):
        projector.project(ids == 1, depth, pose, intr, np.zeros((10, 10), bool))
    with pytest.raises(ValueError):
        projector.observe(float("nan"), None)


def _obs(x: float, y: float, n: int = 100) -> GoalObservation:
    return GoalObservation(
        cells=(np.array([int(y * 20) + 240]), np.array([int(x * 20) + 240])),
        centroid_world=(x, y), centroid_cell=(int(y * 20) + 240, int(x * 20) + 240), n_inliers=n,
    )


def test_confirmation_needs_two_consistent_detections(cfg):
    projector = GoalProjector(cfg, SemanticMap(cfg).frame)
    assert projector.observe(0.8, _obs(2.0, 1.0)) is None
    goal = projector.observe(0.6, _obs(2.2, 1.1))
    assert goal is not None and goal.n_detections == 2
    assert math.dist(goal.centroid_world, (2.1, 1.05)) < 1e-9
    assert goal.score == 0.8
    # confirmed goals stay confirmed through misses and are refined by consistent sightings
    assert projector.observe(0.0, None) is goal
    refined = projector.observe(0.9, _obs(2.1, 1.05, n=200))
    assert refined.n_detections == 3 and math.dist(refined.centroid_world, (2.1, 1.05)) < 1e-9
    assert projector.observe(0.9, _obs(-3.0, -3.0)) is refined  # a detection elsewhere does not move it
    projector.reset()
    assert projector.confirmed is None and projector.observe(0.9, _obs(2.0, 1.0)) is None


def test_confirmation_resets_on_inconsistent_weak_or_missing_detections(cfg):
    projector = GoalProjector(cfg, SemanticMap(cfg).frame)
    radius = cfg.goal.same_place_radius_m
    assert projector.observe(0.9, _obs(0.0, 0.0)) is None
    assert projector.observe(0.9, _obs(radius + 0.3, 0.0)) is None  # another place: the count restarts at 1
    assert projector.streak_length == 1
    assert projector.observe(0.9, _obs(0.0, 0.0)) is None  # back to the first place: still inconsistent
    assert projector.observe(cfg.goal.detection_threshold - 0.01, _obs(0.0, 0.0)) is None  # too weak
    assert projector.streak_length == 0
    assert projector.observe(0.9, _obs(0.0, 0.0)) is None
    assert projector.observe(0.9, None) is None  # a frame without detection breaks the streak
    assert projector.observe(0.9, _obs(0.05, 0.0)) is None
    goal = projector.observe(cfg.goal.detection_threshold, _obs(0.1, 0.0))  # tau_det itself is enough
    assert goal is not None and math.dist(goal.centroid_world, (0.075, 0.0)) < 1e-9


def test_project_then_observe_end_to_end(cfg, intr):
    # two views of the same object from different poses confirm it, near its true position
    panel = Box(3.0, 0.7, 3.02, 1.3, 0.4, 1.0)
    target = (3.0, 1.0)
    projector = GoalProjector(cfg, SemanticMap(cfg).frame)
    goal = None
    for pose in [(0.0, 0.0, math.atan2(1.0, 3.0)), (0.5, 0.3, math.atan2(0.7, 2.5))]:
        depth, ids = render_depth(intr, pose, cfg.camera.height_m, [panel])
        goal = projector.observe(0.7, projector.project(ids == 1, depth, pose, intr))
    assert goal is not None and math.dist(goal.centroid_world, target) < 0.10


def test_the_mask_boundary_band_on_a_nearer_neighbour_does_not_pull_the_goal_closer(cfg, intr):
    """A mask that spills one pixel onto the object standing in front (a coffee table before the sofa, at
    much the same depth, so the depth band keeps it) must not put goal cells on that neighbour."""
    pose = (0.0, 0.0, 0.0)
    target = Box(2.3, -0.4, 2.6, 0.4, 0.0, 0.9)
    neighbour = Box(2.03, -0.2, 2.05, 0.2, 0.0, 0.5)  # a board 0.25 m in front, hiding the target's foot
    depth, ids = render_depth(intr, pose, cfg.camera.height_m, [target, neighbour])
    mask = ids == 1
    spill = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert (spill & (ids == 2)).sum() > 5

    def nearest_x(c):
        projector = GoalProjector(c, SemanticMap(c).frame)
        obs = projector.project(spill, depth, pose, intr)
        assert obs is not None and obs.accepted
        x, _ = projector.frame.cell_to_world(*obs.cells)
        return float(x.min())

    res = cfg.mapping.resolution_m
    assert nearest_x(cfg) >= target.lo[0] - 1.5 * res
    whole = cfg.model_copy(deep=True)
    whole.goal.mask_erode_px = 0
    assert nearest_x(whole) < target.lo[0] - 0.2  # what the erosion prevents: cells on the board


def test_an_occluder_covering_a_third_of_the_mask_does_not_pull_the_goal_closer(cfg, intr):
    """A segmenter that takes in much of a board half a metre in front of the target (a third of the mask:
    more than the low depth percentile's share, so the percentile band keeps it) must not put goal cells on
    the board: the agent would stop a metre and more from the target."""
    pose = (0.0, 0.0, 0.0)
    target = Box(3.6, -0.15, 3.9, 0.15, 0.0, 0.6)
    board = Box(3.05, 0.0, 3.1, 0.4, 0.0, 0.45)
    depth, ids = render_depth(intr, pose, cfg.camera.height_m, [target, board])
    mask = cv2.dilate((ids == 1).astype(np.uint8), np.ones((11, 11), np.uint8)).astype(bool) & (ids >= 1)
    assert 0.25 < (mask & (ids == 2)).sum() / mask.sum() < 0.45

    def nearest_x(gap):
        c = cfg.model_copy(deep=True)
        c.goal.depth_gap_m = gap
        projector = GoalProjector(c, SemanticMap(c).frame)
        obs = projector.project(mask, depth, pose, intr)
        assert obs is not None and obs.accepted
        x, _ = projector.frame.cell_to_world(*obs.cells)
        return float(x.min()), obs.centroid_world

    res = cfg.mapping.resolution_m
    x_min, centroid = nearest_x(0.2)
    assert x_min >= target.lo[0] - 1.5 * res
    assert target.lo[0] - res <= centroid[0] <= target.hi[0]
    assert nearest_x(None)[0] < board.hi[0] + res  # without the split: cells on the board


def test_median_surface_keeps_the_run_of_depths_that_holds_the_median():
    z = np.array([3.08, 3.6, 3.08, 3.65, 3.7, 5.0, 3.62, 3.63])
    vs, us = np.arange(z.size), np.arange(z.size) * 2
    kv, ku, kz = _median_surface(vs, us, z, 0.2)
    assert kz.tolist() == [3.6, 3.65, 3.7, 3.62, 3.63]  # image order kept
    assert kv.tolist() == [1, 3, 4, 6, 7] and ku.tolist() == [2, 6, 8, 12, 14]
    same = _median_surface(vs, us, np.linspace(2.0, 3.0, 8), 0.2)  # no jump: everything
    assert same[2].size == 8
    far = _median_surface(vs, us, np.array([1.0, 1.05, 1.1, 2.0, 2.1]), 0.2)  # the median on the near run
    assert far[2].tolist() == [1.0, 1.05, 1.1]


def test_a_mask_too_small_to_erode_is_projected_whole(cfg, intr):
    pose = (0.0, 0.0, 0.0)
    depth, ids = render_depth(intr, pose, cfg.camera.height_m, [Box(4.0, -0.03, 4.05, 0.03, 1.0, 1.06)])
    mask = ids == 1
    assert 0 < mask.sum() < 30
    obs = GoalProjector(cfg, SemanticMap(cfg).frame).project(mask, depth, pose, intr)
    assert obs is not None and obs.accepted and obs.n_inliers > 0


def test_a_ray_grazing_the_wall_a_picture_hangs_on_is_blocked_only_under_the_old_rule(cfg, intr):
    wall = Box(-1.0, 1.0, 8.0, 1.1, 0.0, 2.5)
    picture = Box(3.7, 0.97, 4.3, 1.0, 0.9, 1.5)
    pose = (0.0, 0.7, math.atan2(0.27, 4.0))  # 0.3 m from the wall, looking along it at the picture
    depth, ids = render_depth(intr, pose, cfg.camera.height_m, [wall, picture])
    smap = SemanticMap(cfg)
    smap.update(depth, pose, intr)
    # depth noise and cell quantisation spread a mapped wall a cell or two into the room
    spread = cv2.dilate(smap.obstacle_mask().astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    projector = GoalProjector(cfg, smap.frame)
    mask = ids == 2
    assert mask.sum() > 20
    assert projector.project(mask, depth, pose, intr, spread).rejected_reason == REJECT_BEHIND_WALL
    assert projector.project(mask, depth, pose, intr, spread, walls_crossed_only=True).accepted
    # a reflection seen through a wall crosses it, and is still rejected under the new rule
    pose = (0.3, -0.4, 0.0)
    smap, mirror, reflected, _ = _mirror_scene(cfg, intr, pose)
    obs = projector.project(mirror, reflected, pose, intr, smap.obstacle_mask(), walls_crossed_only=True)
    assert obs.rejected_reason == REJECT_BEHIND_WALL


def _cells_obs(cells: list[tuple[int, int]], x: float = 2.0, y: float = 1.0) -> GoalObservation:
    rows, cols = (np.array(v, dtype=np.int64) for v in zip(*cells, strict=True))
    return GoalObservation(cells=(rows, cols), centroid_world=(x, y), centroid_cell=(int(rows[0]), int(cols[0])),
                           n_inliers=len(cells))


@pytest.mark.parametrize("min_support", [1, 2])
def test_a_cell_only_one_observation_put_the_goal_in_is_not_trusted_once_others_agree(cfg, min_support):
    cfg.goal.cell_min_support = min_support
    projector = GoalProjector(cfg, SemanticMap(cfg).frame)
    body = [(260, 280), (260, 281), (261, 280)]
    bled = (250, 270)  # one frame's mask spilled onto the neighbour in front: a cell half a metre nearer
    assert projector.observe(0.8, _cells_obs(body + [bled])) is None
    goal = projector.observe(0.8, _cells_obs(body[:2]))
    cells = set(zip(*(v.tolist() for v in goal.cells), strict=True))
    if min_support == 1:
        assert cells == set(body) | {bled}  # the union of what any observation saw
    else:
        assert cells == set(body[:2])  # what both observations saw
    # a later sighting that sees the third body cell again makes it trusted; the spill stays out
    refined = projector.observe(0.8, _cells_obs([body[2]]))
    cells = set(zip(*(v.tolist() for v in refined.cells), strict=True))
    assert cells == (set(body) | {bled} if min_support == 1 else set(body))
    # while no cell has the support asked for (one observation only), the goal keeps every cell it has
    cfg.goal.cell_min_support = 3
    fresh = GoalProjector(cfg, SemanticMap(cfg).frame)
    fresh.observe(0.8, _cells_obs(body))
    goal = fresh.observe(0.8, _cells_obs([(300, 300)]))
    assert goal is not None and len(goal.cells[0]) == len(body) + 1
