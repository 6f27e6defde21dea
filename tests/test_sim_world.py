import math

import numpy as np
import pytest
from goalvlm.actions import Action
from goalvlm.config import GoalVLMConfig
from goalvlm.sim.navigation import NavigationGrid
from goalvlm.sim.render import agent_instance_id
from goalvlm.sim.scene import make_box_room_scene
from goalvlm.sim.world import ActuationNoise, World, place_agents


@pytest.fixture(scope="module")
def scene():
    return make_box_room_scene()  # 4 x 4 m, inner walls at +-2; fridge, table (legs), mug, mirror in y < 0


@pytest.fixture(scope="module")
def empty_scene():
    return make_box_room_scene(with_objects=False)


@pytest.fixture(scope="module")
def nav(scene):
    return NavigationGrid(scene)


def make_world(scene, nav, poses, **kw):
    return World(scene, GoalVLMConfig(), num_agents=len(poses), seed=0, start_poses=poses, navigation=nav, **kw)


# ---------------------------------------------------------------- navigation grid
def test_footprint_keeps_the_agent_radius_from_walls_and_objects(nav, scene):
    assert nav.is_navigable(0.0, 0.5)
    assert nav.is_navigable(2.0 - 0.20, 0.5)  # 20 cm from the wall: the 17 cm body fits
    assert not nav.is_navigable(2.0 - 0.10, 0.5)
    assert not nav.is_navigable(-2.0 + 0.10, 0.5)
    assert not nav.is_navigable(3.0, 0.0)  # outside the house
    table = scene.instances[2]
    cx, cy = table.center[:2]
    assert not nav.is_navigable(cx, cy)  # under the table top: the body does not fit
    assert not nav.is_navigable(table.bbox_max[0] + 0.1, cy)
    assert nav.is_navigable(table.bbox_max[0] + 0.25, cy)
    # rows follow +y, columns +x (goalvlm.geometry.MapFrame)
    r0, c0 = nav.to_cell(0.0, 0.0)
    r1, c1 = nav.to_cell(0.5, 0.0)
    r2, c2 = nav.to_cell(0.0, 0.5)
    assert (r1, c1) == (r0, c0 + 10) and (r2, c2) == (r0 + 10, c0)
    assert nav.num_components == 1


def test_geodesic_equals_straight_line_in_an_empty_room_and_detours_around_obstacles(empty_scene, scene, nav):
    empty = NavigationGrid(empty_scene)
    for a, b in [((-1.5, -1.5), (1.5, 1.5)), ((-1.0, 0.3), (1.2, 0.3)), ((0.0, -1.6), (0.2, 1.6))]:
        d = empty.shortest_path_length(a, b)
        assert d == pytest.approx(math.dist(a, b), rel=0.01, abs=0.02)
    # through the table there is no straight path: the geodesic bends around it
    a, b = (-0.4, -0.2), (-0.4, -1.65)
    assert nav.shortest_path_length(a, b) > math.dist(a, b) + 0.3
    assert nav.shortest_path_length(a, (3.0, 0.0)) == math.inf


def test_success_region_is_within_one_metre_of_the_surface(nav, scene):
    region = nav.success_region([1])  # the refrigerator
    assert region.any()
    rows, cols = np.nonzero(region)
    for r, c in zip(rows[::7], cols[::7], strict=True):
        x, y = nav.to_world(r, c)
        assert nav.distance_to_instances(x, y, [1]) <= 1.0 + nav.resolution
    assert region[nav.to_cell(0.7, -1.4)]  # ~0.57 m from its front
    assert not region[nav.to_cell(0.0, 1.0)]  # > 2 m away
    # geodesic distance to the region is 0 inside, grows outside, and a path leads there
    assert nav.geodesic_distance((0.7, -1.4), [1]) == 0.0
    far = nav.geodesic_distance((-1.5, 1.5), [1])
    assert 2.0 < far < 4.5
    path = nav.shortest_path((-1.5, 1.5), [1])
    assert region[nav.to_cell(*path[-1])]
    assert all(nav.is_navigable(x, y) for x, y in path)
    length = sum(math.dist(p, q) for p, q in zip(path, path[1:], strict=False))
    assert length == pytest.approx(far, rel=0.12)


def test_distance_field_is_cached(nav):
    f1 = nav.distance_field([3])
    assert nav.distance_field([3]) is f1
    assert nav.distance_field([2]) is not f1


# ---------------------------------------------------------------- dynamics
def test_forward_into_a_wall_does_not_move_and_does_not_slide(scene, nav):
    w = make_world(scene, nav, [(1.75, 0.5, 0.0)])
    res = w.step({0: Action.FORWARD})[0]
    assert res.collided and res.moved_m == 0.0 and w.pose(0) == (1.75, 0.5, 0.0)
    # at an angle to the wall: still no move at all (no sliding along it)
    w2 = make_world(scene, nav, [(1.75, 0.5, math.radians(30))])
    before = w2.pose(0)
    res = w2.step({0: Action.FORWARD})[0]
    assert res.collided and w2.pose(0) == before


def test_forward_in_free_space_moves_exactly_one_step(scene, nav):
    w = make_world(scene, nav, [(0.0, 0.5, math.pi / 2)])
    res = w.step({0: Action.FORWARD})[0]
    assert not res.collided and res.moved_m == pytest.approx(0.25)
    x, y, th = w.pose(0)
    assert (x, y) == pytest.approx((0.0, 0.75)) and th == pytest.approx(math.pi / 2)


def test_turns_are_30_and_10_degrees(scene, nav):
    w = make_world(scene, nav, [(0.0, 0.5, 0.0)])
    w.step({0: Action.TURN_LEFT})
    assert w.pose(0)[2] == pytest.approx(math.radians(30))
    w.step({0: Action.TURN_RIGHT_S})
    assert w.pose(0)[2] == pytest.approx(math.radians(20))
    w.step({0: Action.STOP})
    assert w.pose(0) == pytest.approx((0.0, 0.5, math.radians(20)))
    assert w.step_count == 3


def test_every_point_along_the_step_is_checked(scene, nav):
    w = make_world(scene, nav, [(-0.4, -0.2, 0.0)])
    # both ends are free but the straight segment crosses the table
    assert nav.is_navigable(-0.4, -0.2) and nav.is_navigable(-0.4, -1.65)
    assert not w.path_is_free(0, (-0.4, -0.2), (-0.4, -1.65))
    assert w.path_is_free(0, (-0.4, -0.2), (0.6, -0.2))


def test_agents_block_each_other(scene, nav):
    w = make_world(scene, nav, [(0.0, 0.5, 0.0), (0.45, 0.5, math.pi)])
    before = w.poses
    res = w.step({0: Action.FORWARD, 1: Action.FORWARD})
    assert res[0].collided and res[1].collided
    assert w.poses == before
    with pytest.raises(ValueError):
        make_world(scene, nav, [(0.0, 0.5, 0.0), (0.2, 0.5, 0.0)])  # overlapping start


def test_agents_see_each_other(scene, nav):
    w = make_world(scene, nav, [(-1.0, 0.8, 0.0), (0.5, 0.8, math.pi)])
    obs0, obs1 = w.observe(0), w.observe(1)
    mid = (obs0.rgb.shape[0] // 2, obs0.rgb.shape[1] // 2)
    assert obs0.instance_ids[mid] == agent_instance_id(1)
    assert obs1.instance_ids[mid] == agent_instance_id(0)
    assert obs0.depth[mid] == pytest.approx(1.5 - 0.17, abs=0.01)
    assert obs0.ground_truth.instances[agent_instance_id(1)].category == "robot"
    assert not (obs0.instance_ids == agent_instance_id(0)).any()  # an agent does not see itself
    assert obs0.pose == (-1.0, 0.8, 0.0) and obs0.step == 0


def test_ground_truth_block_names_the_visible_instances(scene, nav):
    w = make_world(scene, nav, [(1.0, 0.3, math.radians(-150))])
    obs = w.observe(0)
    ids = set(np.unique(obs.instance_ids).tolist()) - {0}
    assert ids and set(obs.ground_truth.instances) == ids
    for iid in ids:
        assert obs.ground_truth.instances[iid].category == scene.instances[iid].category
    assert obs.ground_truth.depth is obs.depth


def test_actuation_noise_is_seeded(scene, nav):
    def run(seed):
        w = World(scene, GoalVLMConfig(), num_agents=1, seed=seed, start_poses=[(0.0, 0.5, math.pi / 2)],
                  navigation=nav, noise=ActuationNoise())
        for a in [Action.FORWARD, Action.TURN_LEFT, Action.FORWARD, Action.TURN_RIGHT_S]:
            w.step({0: a})
        return w.pose(0)

    assert run(1) == run(1)
    assert run(1) != run(2)
    assert math.dist(run(1)[:2], (0.0, 0.5)) == pytest.approx(0.5, abs=0.15)


def test_placement_is_deterministic_near_each_other_and_navigable(scene, nav):
    p1 = place_agents(nav, 3, np.random.default_rng(5))
    p2 = place_agents(nav, 3, np.random.default_rng(5))
    assert p1 == p2
    for i, (x, y, _) in enumerate(p1):
        assert nav.is_navigable(x, y)
        assert math.dist((x, y), p1[0][:2]) <= 1.0 + 1e-9
        for xj, yj, _ in p1[:i]:
            assert math.dist((x, y), (xj, yj)) >= 2 * nav.agent_radius
    w = World(scene, GoalVLMConfig(), num_agents=3, seed=5, navigation=nav)
    assert w.poses == World(scene, GoalVLMConfig(), num_agents=3, seed=5, navigation=nav).poses


def test_bad_actions_and_agents_are_rejected(scene, nav):
    w = make_world(scene, nav, [(0.0, 0.5, 0.0)])
    with pytest.raises(ValueError):
        w.step({0: 17})
    with pytest.raises(ValueError):
        w.step({3: Action.FORWARD})
    with pytest.raises(ValueError):
        make_world(scene, nav, [(1.95, 0.5, 0.0)])  # start inside the wall clearance
    assert w.pose(0) == (0.0, 0.5, 0.0) and w.step_count == 0


def test_an_agent_added_later_is_seen_blocks_and_acts(scene, nav):
    from goalvlm.sim.world import add_teammates

    w = make_world(scene, nav, [(-1.0, 0.8, 0.0)])
    pose = add_teammates(nav, w.poses, 2, np.random.default_rng(3))[-1]
    assert w.add_agent(pose) == 1 and w.num_agents == 2 and w.pose(1) == pose
    assert math.dist(pose[:2], (-1.0, 0.8)) <= 1.0 + 1e-9
    assert w.step({1: Action.TURN_LEFT})[1].pose[2] != pose[2]
    w2 = make_world(scene, nav, [(-1.0, 0.8, 0.0)])
    w2.add_agent((0.5, 0.8, math.pi))
    ids = w2.observe(0).instance_ids
    assert ids[ids.shape[0] // 2, ids.shape[1] // 2] == agent_instance_id(1)
    with pytest.raises(ValueError):
        w2.add_agent((0.6, 0.8, 0.0))  # overlaps agent 1
    with pytest.raises(ValueError):
        w2.add_agent((1.95, 0.5, 0.0))  # inside the wall clearance
    assert w2.num_agents == 2


def test_a_team_of_eight_that_does_not_fit_beside_the_first_agent_is_placed_a_little_farther():
    """Val episode 103 starts in a narrow place: eight agents do not fit within 1 m of the first, so the circle
    widens (and the first agents stay those of the smaller teams' episode)."""
    from goalvlm.sim.episodes import generate_episode
    from goalvlm.sim.world import MAX_SPREAD_FACTOR

    eight = generate_episode("val", 103, num_agents=8)
    two = generate_episode("val", 103, num_agents=2)
    x0, y0, _ = eight.start_poses[0]
    spread = max(math.hypot(x - x0, y - y0) for x, y, _ in eight.start_poses)
    assert len(eight.start_poses) == 8 and eight.start_poses[:2] == two.start_poses
    assert 1.0 < spread <= MAX_SPREAD_FACTOR * 1.0
    gaps = [math.hypot(a[0] - b[0], a[1] - b[1]) for i, a in enumerate(eight.start_poses)
            for b in eight.start_poses[i + 1:]]
    assert min(gaps) >= 2 * 0.17 + 0.05 - 1e-9  # two bodies (radius 0.17 m) and 5 cm apart
