"""HTTP schemas and wire encodings: RLE masks, images, the ground-truth block, converters both ways."""

from __future__ import annotations

import base64
import io
import zlib

import numpy as np
import pytest
from goalvlm import api
from goalvlm.codec import (
    DecodeError,
    b64decode_image,
    b64encode_image,
    decode_image,
    encode_image,
    rle_decode,
    rle_encode,
)
from goalvlm.perception import Detection, FrontierQuery, ReasonRequest, ReasonResult
from PIL import Image
from pydantic import ValidationError

# --- RLE ------------------------------------------------------------------------------------------------------------


def test_rle_is_column_major_and_starts_with_zeros():
    mask = np.array([[0, 1, 1],
                     [0, 1, 0]], dtype=bool)
    # column-major flattening: col0 = 0,0  col1 = 1,1  col2 = 1,0
    assert rle_encode(mask) == [2, 3, 1]
    first_set = np.array([[1, 0], [0, 0]], dtype=bool)
    assert rle_encode(first_set) == [0, 1, 3]


@pytest.mark.parametrize("shape", [(1, 1), (7, 5), (120, 160), (33, 1)])
def test_rle_round_trip(shape):
    rng = np.random.default_rng(sum(shape))
    for density in (0.0, 0.05, 0.5, 1.0):
        mask = rng.random(shape) < density
        counts = rle_encode(mask)
        assert sum(counts) == mask.size
        np.testing.assert_array_equal(rle_decode(counts, *shape), mask)


def test_rle_decode_rejects_runs_that_do_not_fill_the_mask():
    with pytest.raises(DecodeError, match="sum to"):
        rle_decode([2, 3], 2, 3)
    with pytest.raises(DecodeError, match="non-negative"):
        rle_decode([7, -1], 2, 3)


# --- images ---------------------------------------------------------------------------------------------------------


def test_png_round_trip_is_exact_and_jpeg_is_close():
    rng = np.random.default_rng(1)
    rgb = np.zeros((40, 60, 3), np.uint8)
    rgb[:, :30] = (200, 30, 10)
    rgb[:, 30:] = (10, 90, 220)
    np.testing.assert_array_equal(decode_image(encode_image(rgb, "png")), rgb)
    jpeg = decode_image(encode_image(rgb, "jpeg"))
    assert jpeg.shape == rgb.shape
    assert np.abs(jpeg.astype(int) - rgb).mean() < 4  # channel order preserved (a BGR swap would be ~100)
    ids = rng.integers(0, 65536, (30, 20)).astype(np.uint16)
    np.testing.assert_array_equal(b64decode_image(b64encode_image(ids, "png"), mode="gray16"), ids)


@pytest.mark.parametrize(
    "raw, message",
    [
        (b"", "empty"),
        (b"definitely not an image", "not a PNG or JPEG"),
        (b"\x89PNG\r\n\x1a\n" + b"\x00" * 40, "not a PNG or JPEG"),
    ],
)
def test_bad_image_bytes_raise_decode_error(raw, message):
    with pytest.raises(DecodeError, match=message):
        decode_image(raw)


def test_truncated_png_is_corrupt():
    raw = encode_image(np.random.default_rng(2).integers(0, 256, (64, 64, 3), dtype=np.uint8), "png")
    with pytest.raises(DecodeError):
        decode_image(raw[: len(raw) // 2])


def test_other_formats_and_huge_images_are_refused_before_decoding():
    buf = io.BytesIO()
    Image.new("RGB", (8, 8)).save(buf, format="BMP")
    with pytest.raises(DecodeError, match="PNG or JPEG"):
        decode_image(buf.getvalue())
    huge = encode_image(np.zeros((4100, 4100), np.uint8), "png")
    with pytest.raises(DecodeError, match="pixels allowed"):
        decode_image(huge)


def test_bad_base64_is_a_decode_error():
    with pytest.raises(DecodeError, match="base64"):
        b64decode_image("!!!not base64!!!")


# --- detector schemas -----------------------------------------------------------------------------------------------


def _gt_scene():
    from _serving import scene

    return scene()


def test_detect_request_round_trip_is_exact_for_ids_agents_and_depth():
    rgb, gt = _gt_scene()
    req = api.encode_detect_request(rgb, ["fridge", "sofa"], 0.4, gt)
    wire = api.DetectRequest.model_validate_json(req.model_dump_json())
    rgb2, prompts, threshold, gt2 = api.decode_detect_request(wire)
    np.testing.assert_array_equal(rgb2, rgb)
    assert prompts == ["fridge", "sofa"] and threshold == 0.4
    assert gt2.instance_ids.dtype == np.int32
    np.testing.assert_array_equal(gt2.instance_ids, gt.instance_ids)
    assert gt2.instance_ids.max() == 300 and gt2.instance_ids.min() == -2
    assert gt2.depth.dtype == np.float32
    np.testing.assert_array_equal(gt2.depth, gt.depth)
    assert gt2.instances[7].category == "sofa" and gt2.instances[300].room == "bathroom"


def test_millimetre_png_depth_is_the_compact_option():
    rgb, gt = _gt_scene()
    req = api.encode_detect_request(rgb, ["fridge"], 0.4, gt, depth_encoding="png_mm")
    assert req.ground_truth.depth_f32 is None and req.ground_truth.depth_mm_png
    depth = api.decode_detect_request(req)[3].depth
    np.testing.assert_allclose(depth, gt.depth, atol=5e-4)
    with pytest.raises(ValidationError, match="not both"):
        api.GroundTruthModel(instance_ids_png="AA==", depth_f32="AA==", depth_mm_png="AA==")


def test_bad_exact_depth_is_a_decode_error():
    rgb, gt = _gt_scene()
    req = api.encode_detect_request(rgb, ["fridge"], 0.3, gt)
    req.ground_truth.depth_f32 = base64.b64encode(b"not zlib at all").decode()
    with pytest.raises(DecodeError, match="not zlib"):
        api.decode_detect_request(req)
    bomb = zlib.compress(bytes(50_000_000))  # ~50 kB that would expand to 50 MB
    req.ground_truth.depth_f32 = base64.b64encode(bomb).decode()
    with pytest.raises(DecodeError, match="float32 values but the image is 160x120"):
        api.decode_detect_request(req)


def test_ground_truth_of_another_size_is_refused():
    rgb, gt = _gt_scene()
    req = api.encode_detect_request(rgb, ["fridge"], 0.3, gt)
    req.ground_truth.instance_ids_png = b64encode_image(np.zeros((10, 10), np.uint16))
    with pytest.raises(DecodeError, match="instance ids are 10x10 but the image is 160x120"):
        api.decode_detect_request(req)
    req = api.encode_detect_request(rgb, ["fridge"], 0.3, gt, depth_encoding="png_mm")
    req.ground_truth.depth_mm_png = b64encode_image(np.zeros((120, 150), np.uint16))
    with pytest.raises(DecodeError, match="depth is 150x120"):
        api.decode_detect_request(req)


@pytest.mark.parametrize(
    "change, field",
    [
        ({"prompts": []}, "prompts"),
        ({"prompts": ["  "]}, "prompts"),
        ({"prompts": ["chair", "chair"]}, "prompts"),
        ({"threshold": 1.5}, "threshold"),
        ({"threshold": float("nan")}, "threshold"),
        ({"image": ""}, "image"),
        ({"surprise": 1}, "surprise"),
    ],
)
def test_detect_request_validation(change, field):
    good = {"image": base64.b64encode(b"x").decode(), "prompts": ["chair"], "threshold": 0.3}
    with pytest.raises(ValidationError) as info:
        api.DetectRequest.model_validate({**good, **change})
    assert field in str(info.value)


def test_detect_response_groups_by_prompt_and_round_trips_masks():
    rng = np.random.default_rng(3)
    masks = [rng.random((12, 16)) < 0.3 for _ in range(3)]
    dets = [Detection("chair", 0.9, (0, 0, 5, 5), masks[0], "chair"),
            Detection("table", 0.5, (1, 2, 9, 9), masks[1]),
            Detection("chair", 0.4, (3, 3, 4, 4), masks[2], "chair")]
    timing = api.DetectTiming(decode_ms=1, inference_ms=2, encode_ms=3, total_ms=6)
    resp = api.encode_detect_response(dets, ["chair", "table", "lamp"], "sim", (12, 16), timing)
    assert [r.prompt for r in resp.results] == ["chair", "table", "lamp"]
    assert [len(r.detections) for r in resp.results] == [2, 1, 0]
    back = api.decode_detect_response(api.DetectResponse.model_validate_json(resp.model_dump_json()))
    assert [(d.prompt, d.score, d.box) for d in back] == [("chair", 0.9, (0, 0, 5, 5)), ("chair", 0.4, (3, 3, 4, 4)),
                                                          ("table", 0.5, (1, 2, 9, 9))]
    np.testing.assert_array_equal(back[0].mask, masks[0])
    np.testing.assert_array_equal(back[2].mask, masks[1])


def test_backend_output_that_does_not_fit_the_image_is_refused():
    timing = api.DetectTiming(decode_ms=0, inference_ms=0, encode_ms=0, total_ms=0)
    wrong_size = Detection("chair", 0.9, (0, 0, 1, 1), np.zeros((5, 5), bool))
    with pytest.raises(ValueError, match="mask"):
        api.encode_detect_response([wrong_size], ["chair"], "x", (12, 16), timing)
    not_asked = Detection("sofa", 0.9, (0, 0, 1, 1), np.zeros((12, 16), bool))
    with pytest.raises(ValueError, match="not asked"):
        api.encode_detect_response([not_asked], ["chair"], "x", (12, 16), timing)


# --- reasoner schemas -----------------------------------------------------------------------------------------------


def test_reason_request_and_response_round_trip():
    yy, xx = np.mgrid[0:24, 0:32]
    rgb = np.stack([xx * 8, yy * 10, np.full_like(xx, 128)], axis=-1).astype(np.uint8)  # smooth: JPEG-friendly
    frontiers = [FrontierQuery(3, 2.5, -0.4, ["sink", " "]), FrontierQuery(9, 1.0, 2.0)]
    req = ReasonRequest(goal="a red mug", frontiers=frontiers, rgb=rgb, visible_labels=["table"],
                        history=["turned left"])
    wire = api.ReasonRequest.model_validate_json(api.encode_reason_request(req).model_dump_json())
    back = api.decode_reason_request(wire)
    assert back.goal == "a red mug" and back.visible_labels == ["table"] and back.history == ["turned left"]
    assert [(f.frontier_id, f.distance_m, f.bearing_rad, f.landmarks) for f in back.frontiers] == [
        (3, 2.5, -0.4, ["sink"]), (9, 1.0, 2.0, [])]
    assert back.rgb.shape == rgb.shape and np.abs(back.rgb.astype(int) - rgb).mean() < 4  # JPEG

    result = ReasonResult("a kitchen", "kitchen", {"kitchen": 0.8, "hallway": 0.2}, 0.7, {3: 0.25, 9: 0.75}, "prior")
    resp = api.encode_reason_response(result, timing_ms=1.5)
    assert [s.model_dump() for s in resp.frontier_scores] == [{"frontier_id": 3, "score": 0.25},
                                                              {"frontier_id": 9, "score": 0.75}]
    assert api.decode_reason_response(api.ReasonResponse.model_validate_json(resp.model_dump_json())) == result


@pytest.mark.parametrize(
    "change, message",
    [
        ({"goal": ""}, "goal"),
        ({"frontiers": [{"frontier_id": 1, "distance_m": 1, "bearing_rad": 0}] * 2}, "unique"),
        ({"frontiers": [{"frontier_id": 1, "distance_m": -1, "bearing_rad": 0}]}, "distance_m"),
        ({"frontiers": [{"frontier_id": 1, "distance_m": 1, "bearing_rad": float("inf")}]}, "bearing_rad"),
        ({"frontiers": [{"frontier_id": i, "distance_m": 1, "bearing_rad": 0} for i in range(17)]}, "frontiers"),
    ],
)
def test_reason_request_validation(change, message):
    with pytest.raises(ValidationError) as info:
        api.ReasonRequest.model_validate({"goal": "chair", **change})
    assert message in str(info.value)


def test_openapi_documents_the_image_encoding():
    schema = api.DetectRequest.model_json_schema()
    image = schema["properties"]["image"]
    assert image["contentEncoding"] == "base64" and "PNG or JPEG" in image["description"]
    assert "column-major" in api.RLEMask.model_json_schema()["description"]


def test_the_policys_default_prompts_fit_one_detect_request():
    from goalvlm.api import MAX_PROMPTS
    from goalvlm.config import PolicyConfig

    # a description goal, its head noun and every landmark: what an agent sends each step
    assert len(PolicyConfig().landmark_vocabulary) + 2 <= MAX_PROMPTS


def test_a_detect_request_with_more_instances_than_a_frame_can_show_is_refused():
    from pydantic import ValidationError

    rgb, gt = _gt_scene()
    req = api.encode_detect_request(rgb, ["fridge"], 0.4, gt)
    body = req.model_dump()
    body["ground_truth"]["instances"] = [{"instance_id": i, "category": f"thing {i}"}
                                         for i in range(1, api.MAX_INSTANCES + 2)]
    with pytest.raises(ValidationError, match="at most 1024"):
        api.DetectRequest.model_validate(body)
