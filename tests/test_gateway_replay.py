"""Replayed RGB-D recordings reach the bus as Observation messages an agent can use (no vehicle needed)."""

from __future__ import annotations

import numpy as np
import pytest
from goalvlm import bus
from goalvlm.actions import Action
from goalvlm.config import GoalVLMConfig
from goalvlm.drone.sources import write_npz_recording
from goalvlm.geometry import CameraIntrinsics, depth_to_world
from goalvlm.messages import Command, CommandResult, Observation, VehicleStatus
from goalvlm.serve import load_service_module

MISSION = "replay"
gateway_app = load_service_module("gateway")


def _replay(recording: str, n_frames: int, **gateway):
    settings = dict(agent_id=2, mavlink_url="none", source="recording", recording_path=recording,
                    pose_source="recording", frame_hz=50.0)
    settings.update(gateway)
    cfg = GoalVLMConfig(bus={"mission": MISSION}, gateway=settings)
    endpoint = bus.free_tcp_endpoint()
    agent = bus.Node.open(MISSION, "agent", 2, listen=[endpoint])
    inbox = agent.inbox(bus.key_obs(MISSION, 2), Observation, maxsize=64)
    results = agent.inbox(bus.key_cmd_result(MISSION, 2), CommandResult)
    status = agent.inbox(bus.key_vehicle(MISSION, 2), VehicleStatus)
    gw_node = bus.Node.open(MISSION, "gateway", 2, connect=[endpoint])
    assert gw_node.wait_for_subscribers(bus.key_obs(MISSION, 2), 5.0)
    gw = gateway_app.build(cfg, node=gw_node).start()
    try:
        frames = []
        while len(frames) < n_frames:
            obs = inbox.get(5.0)
            assert obs is not None, f"only {len(frames)} of {n_frames} frames arrived"
            frames.append(obs)
        assert agent.alive("gateway", timeout_s=1.0) == [("gateway", "2")]
        agent.publish(bus.key_cmd(MISSION, 2), Command(agent_id=2, seq=9, action=Action.FORWARD))
        res = results.get(5.0)
        st = status.get(5.0)
        return cfg, frames, res, st, agent.drops.total()
    finally:
        gw.stop()
        gw_node.close()
        agent.close()


def _check_agent_can_use(obs: Observation, cfg: GoalVLMConfig) -> np.ndarray:
    assert obs.rgb.shape == (cfg.camera.processed_height, cfg.camera.processed_width, 3)
    points = depth_to_world(obs.depth, obs.camera, obs.pose, obs.camera_height_m, obs.elevation_rad)
    assert points.shape == (*obs.depth.shape, 3)
    return points


def test_synthetic_recording_replays_onto_the_bus(tmp_path):
    rng = np.random.default_rng(0)
    n = 5
    intr = CameraIntrinsics(80, 60, 70.0, 70.0, 39.5, 29.5)
    rgb = rng.integers(0, 256, (n, 60, 80, 3), dtype=np.uint8)
    depth = np.full((n, 60, 80), 2.0, np.float32)
    poses = np.array([[0.2 * i, 0.1, 1.3, 0.05 * i] for i in range(n)])
    rec = write_npz_recording(tmp_path / "tiny.npz", rgb, depth, intr, poses)
    cfg, frames, res, st, drops = _replay(str(rec), n)
    assert [f.seq for f in frames] == list(range(n))
    for i, obs in enumerate(frames):
        assert obs.agent_id == 2
        assert obs.pose == pytest.approx((0.2 * i, 0.1, 0.05 * i))
        assert obs.camera_height_m == pytest.approx(1.3)
        assert obs.intrinsics.to_camera() == intr.scaled(cfg.camera.processed_width, cfg.camera.processed_height)
        assert np.allclose(obs.depth, 2.0, atol=0.5e-3)
        pts = _check_agent_can_use(obs, cfg)
        # flat depth 2 m straight ahead, level camera: the centre pixel lands 2 m along the heading
        cy, cx = np.array(obs.depth.shape) // 2
        assert pts[cy, cx, 0] == pytest.approx(0.2 * i + 2.0 * np.cos(0.05 * i), abs=0.05)
    # replay only: commands are answered, never executed, and the status says why
    assert res is not None and res.seq == 9 and res.status == "refused" and "replay" in res.reason
    assert st is not None and st.mode == "REPLAY" and not st.link_ok
    assert drops == 0


def test_tum_frames_replay_as_observations(tum_dir):
    cfg, frames, _, _, drops = _replay(str(tum_dir), 4)
    assert drops == 0
    first = frames[0]
    assert first.pose[0] == pytest.approx(1.340644) and first.camera_height_m == pytest.approx(1.657654)
    assert -1.0 < first.elevation_rad < 0.0  # the fr1/xyz camera looks down at the desk
    valid = first.depth[first.depth > 0]
    assert valid.size > 0.5 * first.depth.size and valid.min() > 0.3 and valid.max() < 10.0
    # TUM is 640 x 480 (4:3) resized to 160 x 120: uniform scale, fx/fz keep the sensor's ratio
    assert first.intrinsics.fx == pytest.approx(517.3 / 4) and first.intrinsics.fz == pytest.approx(516.5 / 4)
    _check_agent_can_use(first, cfg)
