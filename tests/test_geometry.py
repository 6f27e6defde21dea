import math

import numpy as np
import pytest
from goalvlm.config import CameraConfig, GoalVLMConfig
from goalvlm.geometry import (
    CameraIntrinsics,
    MapFrame,
    backproject,
    body_to_world,
    camera_to_body,
    depth_to_world,
    world_to_body,
    wrap_angle,
)


def test_paper_intrinsics_formula():
    intr = CameraIntrinsics.from_config(CameraConfig())
    f_s = 360 / (2 * math.tan(math.radians(21.0)))
    assert intr.fx == pytest.approx(f_s * 160 / 360)
    assert intr.fz == pytest.approx(f_s * 120 / 640)
    assert (intr.cx, intr.cy) == (79.5, 59.5)
    assert intr.fx != pytest.approx(intr.fz)
    assert math.degrees(intr.hfov_rad) == pytest.approx(42.0)


def test_backproject_centre_pixel_lies_on_optical_axis():
    intr = CameraIntrinsics(width=5, height=3, fx=2.0, fz=3.0, cx=2.0, cy=1.0)
    depth = np.full((3, 5), 2.0, np.float32)
    pts = backproject(depth, intr)
    np.testing.assert_allclose(pts[1, 2], [0.0, 0.0, 2.0])
    # pixel to the right -> +x (right), pixel below -> +y (down), scaled by its own focal length
    np.testing.assert_allclose(pts[1, 3], [1.0, 0.0, 2.0])
    np.testing.assert_allclose(pts[2, 2], [0.0, 2.0 / 3.0, 2.0], rtol=1e-6)


def test_camera_to_body_axes_and_height():
    p = np.array([[1.0, -0.5, 3.0]])  # right 1, up 0.5, forward 3
    b = camera_to_body(p, height_m=1.31)
    np.testing.assert_allclose(b, [[3.0, -1.0, 1.81]], rtol=1e-6)


def test_elevation_tilts_optical_axis():
    # camera pitched down 30 deg: a point 2 m along the optical axis is below the camera
    b = camera_to_body(np.array([[0.0, 0.0, 2.0]]), height_m=1.0, elevation_rad=math.radians(-30))
    np.testing.assert_allclose(b[0], [2 * math.cos(math.radians(30)), 0.0, 1.0 - 1.0], atol=1e-6)


def test_body_world_round_trip_and_heading():
    pose = (1.0, -2.0, math.radians(90))
    w = body_to_world(np.array([[1.0, 0.0, 0.5]]), pose)
    np.testing.assert_allclose(w[0], [1.0, -1.0, 0.5], atol=1e-6)  # forward is +y at theta=90
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(20, 3)).astype(np.float32)
    np.testing.assert_allclose(world_to_body(body_to_world(pts, pose), pose), pts, atol=1e-5)


def test_map_frame_cells():
    frame = MapFrame(resolution_m=0.05, size_cells=480)
    assert frame.pose_to_cell((0.0, 0.0, 0.0)) == (240, 240)
    row, col = frame.world_to_cell(1.0, -0.5)
    assert (int(row), int(col)) == (230, 260)  # rows follow y, cols follow x
    x, y = frame.cell_to_world(row, col)
    assert abs(x - 1.0) <= 0.05 and abs(y + 0.5) <= 0.05
    assert not frame.in_bounds(-1, 5) and frame.in_bounds(0, 479)


def test_depth_to_world_flat_floor_height():
    cfg = GoalVLMConfig()
    intr = CameraIntrinsics.from_config(cfg.camera)
    # analytic floor depth: for image row v below the centre, z = h * fz / (v - cy)
    v = np.arange(intr.height, dtype=np.float32)[:, None]
    with np.errstate(divide="ignore"):
        z = np.where(v > intr.cy, cfg.camera.height_m * intr.fz / (v - intr.cy), 0.0)
    depth = np.broadcast_to(z, (intr.height, intr.width)).astype(np.float32)
    pts = depth_to_world(depth, intr, (0.0, 0.0, 0.3), cfg.camera.height_m)
    valid = depth > 0
    np.testing.assert_allclose(pts[..., 2][valid], 0.0, atol=1e-4)


def test_wrap_angle():
    assert wrap_angle(3 * math.pi) == pytest.approx(-math.pi)
    np.testing.assert_allclose(wrap_angle(np.array([0.1, 2 * math.pi + 0.1])), [0.1, 0.1], atol=1e-9)


def test_config_env_override(monkeypatch, tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("mapping:\n  resolution_m: 0.1\ncamera:\n  hfov_deg: 79\n")
    monkeypatch.setenv("GOALVLM_CAMERA__HFOV_DEG", "60")
    cfg = GoalVLMConfig.load(f)
    assert cfg.mapping.resolution_m == 0.1
    assert cfg.camera.hfov_deg == 60.0
    assert cfg.obstacle_band_m == pytest.approx((0.25, 1.81))
    bad = tmp_path / "bad.yaml"
    bad.write_text("mapping:\n  no_such_key: 1\n")
    with pytest.raises(ValueError):
        GoalVLMConfig.load(bad)
