"""Bus message schemas: round trips, documented precision, and every way a payload can be wrong."""

from __future__ import annotations

import zlib

import msgpack
import numpy as np
import pytest
from goalvlm.actions import Action
from goalvlm.geometry import CameraIntrinsics
from goalvlm.messages import (
    MESSAGE_TYPES,
    AgentState,
    AssignedFrontier,
    Assignment,
    Command,
    CommandResult,
    DropCounter,
    DropReason,
    Event,
    FrontierUtilities,
    FrontierUtility,
    FusedMap,
    InstanceRecord,
    Intrinsics,
    MapUpdate,
    Message,
    MessageError,
    Observation,
    Setpoint,
    SharedGoal,
    SimControl,
    SimGroundTruth,
    SimReport,
    Task,
    VehicleStatus,
    array_to_blob,
    blob_to_array,
    changed_window,
    decode,
    decode_any,
    encode,
)
from goalvlm.perception import InstanceInfo

H, W = 120, 160


def _intrinsics() -> Intrinsics:
    return Intrinsics.from_camera(CameraIntrinsics.from_sensor(360, 640, W, H, 42.0))


def _smooth_rgb(rng: np.random.Generator) -> np.ndarray:
    # rendered frames are smooth with edges; pure noise would not say anything about real sizes
    yy, xx = np.mgrid[0:H, 0:W]
    base = np.stack([xx * 255 // W, yy * 255 // H, (xx + yy) % 256], axis=-1)
    base[40:80, 60:100] = (200, 30, 30)
    return (base + rng.integers(0, 4, base.shape)).clip(0, 255).astype(np.uint8)


def _depth(rng: np.random.Generator) -> np.ndarray:
    d = np.linspace(0.5, 5.0, W, dtype=np.float32)[None, :].repeat(H, axis=0)
    d += rng.normal(0, 0.01, d.shape).astype(np.float32)
    d[:5, :5] = 0.0  # no measurement
    return d


def _observation(rng: np.random.Generator, **kw) -> Observation:
    ids = np.zeros((H, W), np.int32)
    ids[40:80, 60:100] = 7
    gt = SimGroundTruth(
        instance_ids=ids,
        instances=[InstanceRecord(instance_id=7, category="sofa", description="a red sofa", room="living room",
                                  attributes={"colour": "red"})],
    )
    defaults = dict(agent_id=1, seq=42, timestamp=12.5, rgb=_smooth_rgb(rng), depth=_depth(rng), pose=(1.0, -2.0, 0.5),
                    intrinsics=_intrinsics(), camera_height_m=1.31, elevation_rad=-0.1, ground_truth=gt)
    defaults.update(kw)
    return Observation(**defaults)


def _map(rng: np.random.Generator, n: int = 480) -> np.ndarray:
    m = np.zeros((4, n, n), np.float32)
    m[:, 200:260, 200:260] = rng.random((4, 60, 60)) > 0.5
    return m


def _all_messages(rng: np.random.Generator) -> list[Message]:
    full = _map(rng)
    return [
        _observation(rng),
        Command(agent_id=0, seq=3, action=Action.TURN_LEFT_S),
        Command(agent_id=0, seq=4, setpoint=Setpoint(x=1.0, y=2.0, theta=0.3, z=1.2)),
        Command(agent_id=0, seq=5, vehicle="takeoff"),
        CommandResult(agent_id=0, seq=3, status="refused", reason="outside the fence", pose=(0.0, 0.0, 0.0)),
        MapUpdate.from_maps(2, 9, full, None, ["obstacle", "explored", "goal", "visited"], 0.05),
        FusedMap(version=3, resolution_m=0.05, channel_names=["a", "b", "c", "d"], channels=full, contributors=[0, 1],
                 agent_poses={0: (0.0, 1.0, 0.0), 1: (2.0, 1.0, 3.0)}, contributor_seqs={0: 7, 1: 8}, complete_seq=7,
                 goals={1: SharedGoal(task="ep-0/1", centroid_world=(1.5, -0.5), cells=[(3, 4), (3, 5)], score=0.8,
                                      n_detections=2)}),
        FrontierUtilities(agent_id=1, seq=8, pose=(0.0, 0.0, 0.0), frontiers=[
            FrontierUtility(frontier_id=0, waypoint=(10, 20), world_xy=(-1.0, 2.0), utility=0.7),
            FrontierUtility(frontier_id=1, waypoint=(30, 5), world_xy=(3.0, -2.5), utility=0.2)]),
        Assignment(version=5, assignments=[AssignedFrontier(agent_id=0, frontier_id=1, waypoint=(30, 5)),
                                           AssignedFrontier(agent_id=1, frontier_id=0, waypoint=(10, 20),
                                                            world_xy=(-1.0, 2.0), utility=0.7)]),
        Task(episode_id="ep-0", index=1, num_subtasks=5, goal_text="the blue armchair", kind="description",
             category="armchair"),
        Task(episode_id="ep-0", index=2, num_subtasks=5, goal_text="", kind="image", category="bed",
             goal_image=_smooth_rgb(rng)),
        AgentState(agent_id=1, seq=8, pose=(0.0, 1.0, -3.0), mode="exploring", goal_text="sofa", frontier_id=2,
                   waypoint=(4, 5), degraded={"reasoner": True}, why="reasoner unreachable: value map only"),
        Event(kind="subtask_success", source="mission/0", payload={"episode": "ep-0", "spl": 0.5, "ids": [1, 2]}),
        SimControl(request_id=1, op="load", split="val", episode_index=3, seed=0, num_agents=2, house="small"),
        SimControl(request_id=2, op="run", episode_id="val_00003", subtask_index=0, step_budget=40),
        SimReport(request_id=2, status="subtask_end", episode_id="val_00003", subtask_index=0, step=2, seq=9,
                  poses={0: (0.0, 1.0, 0.5), 1: (1.0, 1.0, 0.0)}, stop_agent=1,
                  trajectory=[[(0.0, 1.0), (1.0, 1.0)], [(0.25, 1.0), (1.0, 1.0)]]),
        VehicleStatus(agent_id=0, mode="GUIDED", armed=True, battery_voltage_v=15.8, ekf_ok=True, link_ok=True,
                      pose=(0.0, 0.0, 1.0), altitude_m=1.0),
    ]


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and bool(np.array_equal(a, b))
    if isinstance(a, Message | InstanceRecord | SimGroundTruth | Setpoint | Intrinsics | FrontierUtility
                  | AssignedFrontier):
        return type(a) is type(b) and all(_same(getattr(a, f), getattr(b, f)) for f in type(a).model_fields)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a == b


def test_every_kind_is_covered_and_round_trips():
    rng = np.random.default_rng(0)
    msgs = _all_messages(rng)
    assert {type(m).KIND for m in msgs} == set(MESSAGE_TYPES)
    for msg in msgs:
        data = encode(msg)
        back = decode(data, type(msg))
        assert _same(decode_any(data), back)
        if isinstance(msg, Observation):
            # depth goes as uint16 millimetres by default: documented precision 0.5 mm
            np.testing.assert_allclose(back.depth, msg.depth, atol=0.5e-3 + 1e-6, rtol=0)
            back = back.model_copy(update={"depth": msg.depth})
        assert _same(msg, back), type(msg).__name__


def test_command_action_comes_back_as_the_enum():
    back = decode(encode(Command(agent_id=0, seq=1, action=Action.FORWARD)), Command)
    assert back.action is Action.FORWARD


@pytest.mark.parametrize("codec", ["zlib", "f16", "mm16"])
def test_depth_codecs_keep_their_documented_precision(codec):
    rng = np.random.default_rng(1)
    obs = _observation(rng, depth_codec=codec)
    obs.depth[10, 10] = np.nan
    back = decode(encode(obs), Observation)
    valid = np.isfinite(obs.depth)
    if codec == "zlib":
        assert np.array_equal(back.depth, obs.depth, equal_nan=True)
    elif codec == "f16":
        np.testing.assert_allclose(back.depth[valid], obs.depth[valid], rtol=2.0**-11, atol=0)
        assert np.isnan(back.depth[10, 10])
    else:
        np.testing.assert_allclose(back.depth[valid], obs.depth[valid], atol=0.5e-3 + 1e-6, rtol=0)
        assert back.depth[10, 10] == 0.0  # not finite -> no measurement
        assert np.all(back.depth[:5, :5] == 0.0)


def test_rgb_png_is_lossless_and_jpeg_is_close():
    rng = np.random.default_rng(2)
    obs = _observation(rng, rgb_codec="png")
    assert np.array_equal(decode(encode(obs), Observation).rgb, obs.rgb)
    jpg = _observation(rng, rgb_codec="jpeg", jpeg_quality=90)
    back = decode(encode(jpg), Observation).rgb
    assert back.shape == jpg.rgb.shape and back.dtype == np.uint8
    assert np.abs(back.astype(int) - jpg.rgb.astype(int)).mean() < 4.0
    assert len(encode(jpg)) < len(encode(obs))


def test_observation_ground_truth_converts_to_perception_types():
    rng = np.random.default_rng(3)
    obs = decode(encode(_observation(rng)), Observation)
    gt = obs.to_ground_truth()
    assert gt is not None and gt.instances[7] == InstanceInfo(7, "sofa", "a red sofa", "living room", {"colour": "red"})
    assert gt.instance_ids.dtype == np.int32 and int(gt.instance_ids[50, 70]) == 7
    assert obs.camera == CameraIntrinsics.from_sensor(360, 640, W, H, 42.0)


def test_map_update_sends_only_the_changed_window_and_applies_back():
    rng = np.random.default_rng(4)
    prev = _map(rng)
    cur = prev.copy()
    cur[1, 100:130, 300:345] = 1.0
    cur[3, 125, 310] = 0.25
    names = ["obstacle", "explored", "goal", "visited"]
    upd = MapUpdate.from_maps(0, 1, cur, prev, names, 0.05)
    assert upd is not None and not upd.full and upd.window == (100, 130, 300, 345)
    assert MapUpdate.from_maps(0, 2, cur, cur.copy(), names, 0.05) is None
    target = prev.copy()
    decode(encode(upd), MapUpdate).apply_to(target)
    assert np.array_equal(target, cur)
    assert changed_window(prev[0], prev[0]) is None


def test_encoded_sizes_are_reasonable(capsys):
    rng = np.random.default_rng(5)
    obs = _observation(rng, ground_truth=None)
    prev = _map(rng)
    cur = prev.copy()
    cur[:, 200:260, 260:320] = rng.random((4, 60, 60)) > 0.5  # a 60 x 60 window of new cells
    upd = MapUpdate.from_maps(0, 1, cur, prev, ["a", "b", "c", "d"], 0.05)
    sizes = {
        "observation_160x120_zlib_mm16": len(encode(obs)),
        "observation_160x120_jpeg_mm16": len(encode(obs.model_copy(update={"rgb_codec": "jpeg"}))),
        "observation_160x120_with_gt": len(encode(_observation(rng))),
        "map_update_60x60x4_float32": len(encode(upd)),
        "map_update_full_480x480x4": len(encode(MapUpdate.from_maps(0, 0, cur, None, ["a", "b", "c", "d"], 0.05))),
        "command": len(encode(Command(agent_id=0, seq=1, action=Action.FORWARD))),
    }
    with capsys.disabled():
        print("\nencoded sizes (bytes):", sizes)
    raw_obs = H * W * 3 + H * W * 4
    assert sizes["observation_160x120_zlib_mm16"] < raw_obs
    assert sizes["observation_160x120_jpeg_mm16"] < raw_obs / 3
    assert sizes["map_update_60x60x4_float32"] < 4 * 60 * 60 * 4 / 2
    assert sizes["map_update_full_480x480x4"] < 50_000  # mostly empty map: zlib keeps it small
    assert sizes["command"] < 200


# ----------------------------------------------------------------------------------------- bad input

def _reason(data, cls=Observation) -> DropReason:
    with pytest.raises(MessageError) as info:
        decode(data, cls)
    return info.value.reason


def test_truncated_bytes_are_rejected_at_every_length():
    data = encode(_observation(np.random.default_rng(6)))
    for cut in [0, 1, 2, 10, 100, len(data) // 2, len(data) - 1]:
        assert _reason(data[:cut]) in (DropReason.MALFORMED, DropReason.INVALID)


def test_random_bytes_and_wrong_python_types_are_rejected():
    rng = np.random.default_rng(7)
    for n in [1, 7, 64, 1000, 20000]:
        assert _reason(rng.integers(0, 256, n, dtype=np.uint8).tobytes()) in (DropReason.MALFORMED,)
    assert _reason("not bytes") is DropReason.MALFORMED  # type: ignore[arg-type]
    assert _reason(msgpack.packb([1, 2, 3])) is DropReason.MALFORMED
    assert _reason(msgpack.packb({"hello": 1})) is DropReason.MALFORMED
    assert _reason(encode(Command(agent_id=0, seq=0, action=Action.STOP)) + b"\x00") is DropReason.MALFORMED


def test_wrong_kind_and_wrong_version():
    data = encode(Command(agent_id=0, seq=0, action=Action.STOP))
    assert _reason(data, Observation) is DropReason.WRONG_KIND
    obj = msgpack.unpackb(data)
    obj["schema_version"] = 99
    assert _reason(msgpack.packb(obj), Command) is DropReason.WRONG_VERSION
    obj["message_kind"] = "teleport"
    with pytest.raises(MessageError) as info:
        decode_any(msgpack.packb(obj))
    assert info.value.reason is DropReason.WRONG_KIND


def _tamper(field: str, **blob_changes) -> bytes:
    obj = msgpack.unpackb(encode(_observation(np.random.default_rng(8), ground_truth=None)))
    obj[field].update(blob_changes)
    return msgpack.packb(obj, use_bin_type=True)


def test_wrong_dtype_shape_and_corrupt_blobs_are_invalid():
    cases = [
        _tamper("rgb", dtype="<f4"),  # RGB must be uint8
        _tamper("depth", dtype="|O"),  # object dtype: never
        _tamper("rgb", shape=[H, W]),  # shape disagrees with the image in the blob
        _tamper("rgb", codec="zlib", data=zlib.compress(b"\x00" * 10)),  # too few bytes for the shape
        _tamper("rgb", codec="raw", data=b"\x00" * (H * W * 3 + 1)),  # one byte too many
        _tamper("depth", shape=[W, H]),  # transposed: disagrees with the intrinsics
        _tamper("depth", data=b"garbage"),  # not zlib
        _tamper("depth", shape=[1 << 20, 1 << 20]),  # absurd size: refused before allocating
        _tamper("rgb", extra=1),  # unknown blob key
        _tamper("rgb", codec="lz5"),
    ]
    for data in cases:
        assert _reason(data) is DropReason.INVALID
    # a zlib bomb: declared shape small, stream inflates much larger -> bounded and refused
    bomb = _tamper("depth", codec="zlib", dtype="<f4", data=zlib.compress(b"\x00" * (50 * H * W * 4)))
    assert _reason(bomb) is DropReason.INVALID


def test_invalid_field_values_are_invalid():
    obj = msgpack.unpackb(encode(Command(agent_id=0, seq=0, action=Action.STOP)))
    for change in [{"action": 17}, {"seq": -1}, {"agent_id": "zero"}, {"action": None}, {"vehicle": "arm"},
                   {"surprise": 1}]:
        bad = dict(obj, **change)
        assert _reason(msgpack.packb(bad), Command) is DropReason.INVALID, change
    state = msgpack.unpackb(encode(AgentState(agent_id=0, seq=0, pose=(0.0, 0.0, 0.0), mode="idle")))
    state["pose"] = [0.0, float("nan"), 0.0]
    assert _reason(msgpack.packb(state), AgentState) is DropReason.INVALID


def test_construction_checks_shapes_and_casts_same_kind_dtypes():
    rng = np.random.default_rng(9)
    obs = _observation(rng, depth=_depth(rng).astype(np.float64))
    assert obs.depth.dtype == np.float32
    with pytest.raises(ValueError):
        _observation(rng, rgb=np.zeros((H, W, 3), np.float32))  # float is not uint8's kind
    with pytest.raises(ValueError):
        _observation(rng, depth=np.zeros((H + 1, W), np.float32))
    with pytest.raises(ValueError):
        Command(agent_id=0, seq=0, action=Action.STOP, vehicle="hold")
    with pytest.raises(ValueError):
        MapUpdate(agent_id=0, seq=0, map_shape=(10, 10), resolution_m=0.05, channel_names=["a"], window=(0, 5, 8, 12),
                  channels=np.zeros((1, 5, 4), np.float32))


def test_blob_helpers_round_trip_every_dtype():
    rng = np.random.default_rng(10)
    for dtype in ["bool", "uint8", "int16", "uint16", "int32", "float16", "float32", "float64"]:
        a = (rng.random((3, 5, 7)) * 100).astype(dtype)
        for codec in ("raw", "zlib"):
            back = blob_to_array(array_to_blob(a, codec))
            assert back.dtype == a.dtype and np.array_equal(back, a)
            assert back.flags.writeable
    big_endian = np.arange(6, dtype=">i4").reshape(2, 3)
    assert np.array_equal(blob_to_array(array_to_blob(big_endian)), big_endian)


def test_drop_counter_counts_per_key_and_reason():
    drops = DropCounter()
    good = encode(Command(agent_id=0, seq=0, action=Action.STOP))
    assert drops.decode_or_count("k/a", good, Command) is not None
    assert drops.decode_or_count("k/a", b"\xff\x00", Command) is None
    assert drops.decode_or_count("k/a", good, Observation) is None
    assert drops.decode_or_count("k/b", b"", Command) is None
    assert drops.stats() == {"k/a": {"malformed": 1, "wrong_kind": 1}, "k/b": {"malformed": 1}}
    assert drops.total() == 3 and drops.total("k/a") == 2 and drops.total(reason=DropReason.MALFORMED) == 2
    assert drops.last_error("k/a").startswith("wrong_kind")
