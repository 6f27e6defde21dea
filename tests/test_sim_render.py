import math

import numpy as np
import pytest
from goalvlm.config import CameraConfig
from goalvlm.geometry import CameraIntrinsics, depth_to_world
from goalvlm.sim.render import OtherAgent, Renderer, agent_id_from_instance, agent_instance_id, camera_rotation
from goalvlm.sim.scene import make_box_room_scene

H_CAM = 1.31


@pytest.fixture(scope="module")
def scene():
    return make_box_room_scene()  # inner walls at x, y = +-2; objects only in y < 0


@pytest.fixture(scope="module")
def intr():
    return CameraIntrinsics.from_config(CameraConfig())  # the paper's 160 x 120, fx != fz


@pytest.fixture(scope="module")
def renderer(scene, intr):
    return Renderer(scene, intr)


def test_wall_two_metres_ahead_has_z_depth_two_everywhere_on_the_middle_row(renderer, intr):
    f = renderer.render((0.0, 0.0, 0.0), H_CAM)
    mid = intr.height // 2
    assert f.depth.shape == (intr.height, intr.width) and f.depth.dtype == np.float32
    np.testing.assert_allclose(f.depth[mid - 1:mid + 1, intr.width // 2 - 1:intr.width // 2 + 1], 2.0, atol=1e-4)
    # off-centre the ray is longer than 2 m, but depth is z along the optical axis
    ray_len = 2.0 * math.hypot(1.0, (0 - intr.cx) / intr.fx)
    assert ray_len > 2.1
    np.testing.assert_allclose(f.depth[mid, [0, intr.width - 1]], 2.0, atol=1e-4)
    assert (f.instance_ids[mid] == 0).all()


def test_depth_back_projects_onto_the_surfaces_with_the_geometry_convention(renderer, intr):
    # facing +y: the wall is at y = 2, image right is world +x, the floor is at z = 0
    pose = (0.8, -0.2, math.pi / 2)
    f = renderer.render(pose, H_CAM)
    pts = depth_to_world(f.depth, intr, pose, H_CAM)
    mid = intr.height // 2
    np.testing.assert_allclose(pts[mid, :, 1], 2.0, atol=1e-3)
    assert pts[mid, 0, 0] < pose[0] - 0.5 < pose[0] + 0.5 < pts[mid, -1, 0]  # facing +y, right is +x
    floor = (pts[..., 2] < 0.3) & (pts[..., 1] < 1.95)
    assert floor[-1].all()  # the bottom row sees the floor
    np.testing.assert_allclose(pts[floor][:, 2], 0.0, atol=1e-3)


def test_elevation_tilts_the_view_up(renderer, intr):
    level = renderer.render((0.0, 0.0, 0.0), H_CAM)
    up = renderer.render((0.0, 0.0, 0.0), H_CAM, elevation=math.radians(20))
    pts_up = depth_to_world(up.depth, intr, (0.0, 0.0, 0.0), H_CAM, math.radians(20))
    mid = intr.height // 2
    # the centre ray rises at 20 deg: it meets the wall x = 2 at 1.31 + 2 tan(20 deg)
    centre = pts_up[mid - 1:mid + 1, intr.width // 2 - 1:intr.width // 2 + 1].reshape(-1, 3).mean(0)
    assert centre[0] == pytest.approx(2.0, abs=1e-3)
    assert centre[2] == pytest.approx(H_CAM + 2.0 * math.tan(math.radians(20)), abs=0.03)
    assert (level.depth != up.depth).any()


def test_instance_ids_match_the_scene(scene, renderer, intr):
    pose = (1.0, 0.3, math.radians(-150))  # looking back across the table, mug and fridge side
    f = renderer.render(pose, H_CAM)
    seen = set(np.unique(f.instance_ids).tolist())
    assert {0, 2} <= seen and seen <= {0, *scene.instances}
    pts = depth_to_world(f.depth, intr, pose, H_CAM)
    for iid in seen - {0, 4}:  # the mirror (4) ranges its reflection, checked below
        inst = scene.instances[iid]
        p = pts[f.instance_ids == iid]
        assert (p >= inst.bbox_min - 0.01).all() and (p <= inst.bbox_max + 0.01).all(), inst.category
    # a structure pixel is not inside any object
    struct = pts[f.instance_ids == 0]
    table = scene.instances[2]
    inside = ((struct > table.bbox_min + 0.02) & (struct < table.bbox_max - 0.02)).all(axis=1)
    assert not inside.any()


def test_mirror_keeps_its_id_and_ranges_the_reflection(scene, renderer, intr):
    mirror = scene.instances[4]  # on the -x wall, 1.1..2.0 m high
    cy = float(mirror.center[1])
    pose = (0.0, cy, math.pi)
    f = renderer.render(pose, H_CAM, elevation=math.radians(15))
    m = f.instance_ids == 4
    assert m.sum() > 50
    # the surface is ~2 m away along the axis; a sensor sees the room behind it, farther than the glass
    assert np.median(f.depth[m]) > 2.5


def test_frames_are_textured_and_shaded_not_flat(renderer, intr):
    f = renderer.render((0.0, 0.0, 0.0), H_CAM)
    wall = f.rgb[intr.height // 2 - 10:intr.height // 2 + 10].reshape(-1, 3).astype(float)
    assert wall.std(axis=0).max() > 4.0
    f2 = renderer.render((0.0, 0.0, math.pi / 2), H_CAM)  # another wall orientation, other shade
    assert abs(f.rgb[60].astype(float).mean() - f2.rgb[60].astype(float).mean()) > 3.0


def test_same_pose_same_frame_and_other_pose_other_frame(scene, intr):
    a = Renderer(scene, intr).render((0.5, -0.2, 2.0), H_CAM)
    b = Renderer(scene, intr).render((0.5, -0.2, 2.0), H_CAM)
    c = Renderer(scene, intr).render((0.5, -0.2, 2.1), H_CAM)
    for x, y in ((a.rgb, b.rgb), (a.depth, b.depth), (a.instance_ids, b.instance_ids)):
        np.testing.assert_array_equal(x, y)
    assert (a.depth != c.depth).any()


def test_a_frame_without_colour_has_the_same_depth_and_ids(scene, renderer, intr):
    mirror = scene.instances[4]
    views = [
        ((0.0, float(mirror.center[1]), math.pi), math.radians(15), (), 4),  # the mirror's 2nd ray sets depth
        ((0.0, 0.0, 0.0), 0.0, [OtherAgent(1.0, 0.0, 0.17, 1.41, agent_id=1)], agent_instance_id(1)),
        ((0.5, -0.2, 2.0), 0.0, (), 0),
    ]
    for pose, elevation, agents, shown in views:
        full = renderer.render(pose, H_CAM, elevation=elevation, other_agents=agents)
        bare = renderer.render(pose, H_CAM, elevation=elevation, other_agents=agents, color=False)
        assert bare.rgb is None and full.rgb is not None
        np.testing.assert_array_equal(bare.depth, full.depth)
        np.testing.assert_array_equal(bare.instance_ids, full.instance_ids)
        assert (bare.instance_ids == shown).sum() > 20


def test_agents_are_visible_and_occluded_by_walls(renderer, intr):
    mid_r, mid_c = intr.height // 2, intr.width // 2
    f = renderer.render((0.0, 0.0, 0.0), H_CAM, other_agents=[OtherAgent(1.0, 0.0, 0.17, 1.41, agent_id=3)])
    centre = f.instance_ids[mid_r - 5:mid_r + 5, mid_c - 2:mid_c + 2]
    assert (centre == agent_instance_id(3)).all()
    assert agent_id_from_instance(agent_instance_id(3)) == 3
    np.testing.assert_allclose(f.depth[mid_r, mid_c], 1.0 - 0.17, atol=0.01)
    # the top of the 1.41 m body is below the top of the image; the wall shows above it
    col = f.instance_ids[:, mid_c]
    assert col[0] == 0 and (col == -4).sum() < intr.height
    # behind the wall it cannot be seen
    hidden = renderer.render((0.0, 0.0, 0.0), H_CAM, other_agents=[(3.0, 0.0, 0.17, 1.41, 3)])
    assert not (hidden.instance_ids < 0).any()
    assert (hidden.depth == renderer.render((0.0, 0.0, 0.0), H_CAM).depth).all()


def test_agent_seen_from_above_shows_its_top(renderer, intr):
    # a drone-height camera pitched down sees the cap of the cylinder
    f = renderer.render((0.0, 0.0, 0.0), 2.2, elevation=math.radians(-45), other_agents=[(0.8, 0.0, 0.2, 1.41)])
    assert (f.instance_ids == agent_instance_id(0)).sum() > 20


def test_camera_rotation_matches_geometry_axes():
    r = camera_rotation(0.0)
    np.testing.assert_allclose(r @ [0, 0, 1], [1, 0, 0], atol=1e-12)  # optical z -> forward
    np.testing.assert_allclose(r @ [1, 0, 0], [0, -1, 0], atol=1e-12)  # right -> -left
    np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, -1], atol=1e-12)  # down -> -up
    np.testing.assert_allclose(camera_rotation(math.pi / 2) @ [0, 0, 1], [0, 1, 0], atol=1e-12)


def test_resolution_is_configurable_and_dual_focal_equals_resize(scene):
    cam = CameraConfig()
    full = CameraIntrinsics.from_sensor(cam.sensor_width, cam.sensor_height, cam.sensor_width, cam.sensor_height,
                                        cam.hfov_deg)
    small = CameraIntrinsics.from_config(cam)
    assert full.scaled(small.width, small.height) == pytest.approx(small)
    big = Renderer(scene, full).render((0.0, 0.0, 0.3), H_CAM)
    assert big.rgb.shape == (640, 360, 3)
    small_f = Renderer(scene, small).render((0.0, 0.0, 0.3), H_CAM)
    # the processed frame sees the same wall row at the same depth as the sensor frame
    np.testing.assert_allclose(np.median(small_f.depth[60]), np.median(big.depth[320]), rtol=0.02)


def test_bad_input_is_rejected(scene, intr, renderer):
    with pytest.raises(ValueError):
        renderer.render((float("nan"), 0.0, 0.0), H_CAM)
    with pytest.raises(ValueError):
        renderer.render((0.0, 0.0, 0.0), H_CAM, other_agents=[(1.0, 0.0)])

    class Broken:
        mesh = scene.mesh
        face_instance = scene.face_instance[:-1]
        face_color = scene.face_color

    with pytest.raises(ValueError):
        Renderer(Broken(), intr)


def test_agent_pixel_window_never_cuts_the_silhouette(scene, intr, monkeypatch):
    fast = Renderer(scene, intr)
    slow = Renderer(scene, intr)
    monkeypatch.setattr(slow, "_agent_pixels", lambda *a: np.arange(slow.num_pixels))
    seen = 0
    for bearing in np.radians([0, 15, 25, 35, 60, 100, 180]):
        for dist in (0.4, 0.8, 1.5):
            other = OtherAgent(dist * math.cos(bearing), 0.3 + dist * math.sin(bearing), 0.17, 1.41, 1)
            for elev in (0.0, math.radians(-30)):
                a = fast.render((0.0, 0.3, 0.0), H_CAM, elev, [other])
                b = slow.render((0.0, 0.3, 0.0), H_CAM, elev, [other])
                np.testing.assert_array_equal(a.instance_ids, b.instance_ids)
                np.testing.assert_array_equal(a.depth, b.depth)
                seen += int((a.instance_ids < 0).any())
    assert seen >= 10


def test_instance_ids_match_a_generated_house(intr):
    from goalvlm.sim.house import generate_house
    from goalvlm.sim.navigation import NavigationGrid

    house = generate_house(10_003)
    nav = NavigationGrid(house)
    renderer = Renderer(house, intr)
    rng = np.random.default_rng(0)
    special = set(np.unique(house.face_instance[house.face_material > 0]).tolist())  # mirrors, glass
    checked = set()
    for _ in range(12):
        x, y = nav.random_navigable_point(rng, nav.largest_component())
        pose = (x, y, float(rng.uniform(-math.pi, math.pi)))
        f = renderer.render(pose, H_CAM)
        ids = set(np.unique(f.instance_ids).tolist())
        assert ids <= {0, *house.instances}
        pts = depth_to_world(f.depth, intr, pose, H_CAM)
        for iid in ids - {0} - special:
            inst = house.instances[iid]
            p = pts[f.instance_ids == iid]
            assert (p >= inst.bbox_min - 0.01).all() and (p <= inst.bbox_max + 0.01).all(), inst.category
            checked.add(iid)
    assert len(checked) >= 5


def test_frames_and_the_navigable_area_do_not_hang_on_the_sign_embree_gives_its_normals(scene, intr, monkeypatch):
    """Embree 2 returns the geometric normal ``Ng`` with the opposite sign to Embree 4; embreex ships both. The
    simulator must read which side a ray met from the mesh, or one version's floor is another's ceiling."""
    from embreex import mesh_construction, rtcore_scene
    from goalvlm.sim import navigation
    from goalvlm.sim.house import generate_house

    house = generate_house(10_003)
    nav = navigation.NavigationGrid(house)
    rng = np.random.default_rng(1)
    views = []  # (scene, pose): random house views, and the box room's mirror (a secondary ray per pixel)
    for _ in range(4):
        x, y = nav.random_navigable_point(rng, nav.largest_component())
        views.append((house, (x, y, float(rng.uniform(-math.pi, math.pi)))))
    views.append((scene, (0.0, float(scene.instances[4].center[1]), math.pi)))
    frames = [Renderer(s, intr).render(p, H_CAM, elevation=math.radians(15)) for s, p in views]
    assert (frames[-1].instance_ids == 4).sum() > 50

    real_scene, real_mesh = rtcore_scene.EmbreeScene, mesh_construction.TriangleMesh

    class FlippedNormals:
        def __init__(self):
            self.scene = real_scene()

        def run(self, *args, **kwargs):
            hits = self.scene.run(*args, **kwargs)
            return {**hits, "Ng": -hits["Ng"]} if isinstance(hits, dict) else hits

    monkeypatch.setattr(rtcore_scene, "EmbreeScene", FlippedNormals)
    monkeypatch.setattr(mesh_construction, "TriangleMesh", lambda scene, triangles: real_mesh(scene.scene, triangles))
    flipped_nav = navigation.NavigationGrid(house)
    assert nav.navigable.sum() > 100
    np.testing.assert_array_equal(flipped_nav.navigable, nav.navigable)
    for (s, pose), frame in zip(views, frames, strict=True):
        other = Renderer(s, intr).render(pose, H_CAM, elevation=math.radians(15))
        np.testing.assert_array_equal(other.rgb, frame.rgb)
        np.testing.assert_array_equal(other.depth, frame.depth)


def test_depth_is_rounded_to_the_configured_step_before_anything_reads_it(scene, intr):
    exact = Renderer(scene, intr)
    rounded = Renderer(scene, intr, depth_quantum_m=0.001)
    pose = (0.0, float(scene.instances[4].center[1]), math.pi)  # facing the mirror: secondary rays too
    a, b = exact.render(pose, H_CAM, math.radians(15)), rounded.render(pose, H_CAM, math.radians(15))
    hit = a.depth > 0
    np.testing.assert_array_equal(a.instance_ids, b.instance_ids)
    primary = hit & (a.instance_ids != 4)
    assert np.abs(a.depth - b.depth)[primary].max() <= 0.0005 + 1e-6
    # a mirror pixel's second ray leaves from the rounded point: two half steps and the moved start
    assert np.abs(a.depth - b.depth)[hit & ~primary].max() <= 0.002
    steps = b.depth[primary] / 0.001
    assert np.abs(steps - np.round(steps)).max() < 1e-2 and not np.array_equal(a.depth, b.depth)
    with pytest.raises(ValueError, match="depth_quantum_m"):
        Renderer(scene, intr, depth_quantum_m=-0.001)


def test_the_world_renders_with_the_configured_depth_step():
    from goalvlm.config import GoalVLMConfig
    from goalvlm.sim.world import World

    cfg = GoalVLMConfig()
    cfg.sim.depth_quantum_m = 0.002
    world = World(make_box_room_scene(), cfg, num_agents=1, seed=0)
    assert world.renderer.depth_quantum_m == 0.002
    assert World(make_box_room_scene(), GoalVLMConfig(), num_agents=1, seed=0).renderer.depth_quantum_m == 0.0
