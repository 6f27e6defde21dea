"""The ``sam3`` detector backend end-to-end on a tiny randomly initialised Sam3Model.

The model and a tiny word-level tokenizer are built here from a small config, saved to a temporary
folder and loaded back through ``Sam3Detector``'s real loading code (``from_pretrained``, local only).
"""

from __future__ import annotations

import importlib.util
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from goalvlm.backends import image_ops
from goalvlm.backends.sam3 import Sam3Detector
from goalvlm.perception import BackendUnavailable, Detection, Detector

IMAGE_SIZE = 56  # model input: 4 x 4 patches of 14 px
NUM_QUERIES = 6
WORDS = ["chair", "table", "sofa", "bed", "red", "blue", "the", "a", "by", "window", "refrigerator", "mug"]


def build_tiny_sam3_checkpoint(folder: Path) -> Path:
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast, Sam3Config, Sam3Model

    torch.manual_seed(0)
    hidden = 32
    specials = ["<|startoftext|>", "<|endoftext|>", "[UNK]"]
    vocab = {token: i for i, token in enumerate(specials + WORDS)}
    config = Sam3Config(
        vision_config={
            "backbone_config": {
                "model_type": "sam3_vit_model", "hidden_size": hidden, "intermediate_size": 64,
                "num_hidden_layers": 2, "num_attention_heads": 2, "image_size": IMAGE_SIZE, "patch_size": 14,
                "window_size": 2, "global_attn_indexes": [1], "pretrain_image_size": IMAGE_SIZE,
            },
            "fpn_hidden_size": hidden,
            "backbone_feature_sizes": [[16, 16], [8, 8], [4, 4]],
        },
        text_config={
            "vocab_size": len(vocab), "hidden_size": hidden, "intermediate_size": 64, "projection_dim": hidden,
            "num_hidden_layers": 1, "num_attention_heads": 2, "max_position_embeddings": 8,
            "bos_token_id": 0, "eos_token_id": 1, "pad_token_id": 1,
        },
        geometry_encoder_config={"hidden_size": hidden, "num_layers": 1, "num_attention_heads": 2,
                                 "intermediate_size": 64},
        detr_encoder_config={"hidden_size": hidden, "num_layers": 1, "num_attention_heads": 2, "intermediate_size": 64},
        detr_decoder_config={"hidden_size": hidden, "num_layers": 1, "num_queries": NUM_QUERIES,
                             "num_attention_heads": 2, "intermediate_size": 64},
        mask_decoder_config={"hidden_size": hidden, "num_attention_heads": 2},
    )
    Sam3Model(config).eval().save_pretrained(folder)

    tokenizer = Tokenizer(models.WordLevel(vocab=vocab, unk_token="[UNK]"))
    tokenizer.normalizer = normalizers.Lowercase()
    tokenizer.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer.post_processor = processors.TemplateProcessing(
        single="<|startoftext|> $A <|endoftext|>", special_tokens=[("<|startoftext|>", 0), ("<|endoftext|>", 1)]
    )
    PreTrainedTokenizerFast(
        tokenizer_object=tokenizer, bos_token="<|startoftext|>", eos_token="<|endoftext|>",
        pad_token="<|endoftext|>", unk_token="[UNK]",
    ).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return build_tiny_sam3_checkpoint(tmp_path_factory.mktemp("tiny-sam3"))


@pytest.fixture(scope="module")
def detector(checkpoint):
    det = Sam3Detector(str(checkpoint), device="cpu", batch_window_ms=2.0, max_batch=8)
    yield det
    det.close()


def image(seed: int, height: int = 48, width: int = 64) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(height, width, 3), dtype=np.uint8)


def reference_scores_and_masks(det: Sam3Detector, rgb: np.ndarray, prompt: str):
    """The plain, unbatched ``Sam3Model`` forward on one (image, prompt) pair."""
    pixel_values = image_ops.preprocess_fixed_size([rgb], det.input_size, det.image_mean, det.image_std)
    encoded = det.tokenizer([prompt], padding="max_length", max_length=det.text_length, truncation=True,
                            return_tensors="pt")
    with torch.inference_mode():
        out = det.model(pixel_values=pixel_values, input_ids=encoded["input_ids"],
                        attention_mask=encoded["attention_mask"])
    scores = (out.pred_logits.sigmoid() * out.presence_logits.sigmoid())[0]
    return scores, out.pred_masks[0], out.pred_boxes[0]


def test_loads_through_from_pretrained_and_detects_every_prompt(detector, checkpoint):
    assert isinstance(detector, Detector) and detector.name == "sam3"
    assert detector.input_size == (IMAGE_SIZE, IMAGE_SIZE)
    assert detector.device.type == "cpu" and detector.dtype == torch.float32
    assert (checkpoint / "model.safetensors").exists()

    rgb = image(1)
    detections = detector.detect(rgb, ["red chair", "mug"], threshold=0.0)
    assert all(isinstance(d, Detection) for d in detections)
    # threshold 0 keeps every query (up to the per-prompt cap), for each prompt, in the prompts' order
    assert [d.prompt for d in detections] == ["red chair"] * NUM_QUERIES + ["mug"] * NUM_QUERIES
    for prompt in ("red chair", "mug"):
        scores = [d.score for d in detections if d.prompt == prompt]
        assert scores == sorted(scores, reverse=True)
        assert all(0.0 <= s <= 1.0 for s in scores)
    for d in detections:
        assert d.mask.shape == rgb.shape[:2] and d.mask.dtype == bool
        x0, y0, x1, y1 = d.box
        assert 0 <= x0 < x1 <= rgb.shape[1] and 0 <= y0 < y1 <= rgb.shape[0]
        assert d.label == d.prompt

    # the threshold filters: a product of two sigmoids never reaches 1
    assert detector.detect(rgb, ["red chair"], threshold=1.0) == []
    median = float(np.median([d.score for d in detections]))
    assert all(d.score >= median for d in detector.detect(rgb, ["red chair", "mug"], threshold=median))


def test_batched_pairs_match_the_plain_model_forward(detector):
    """The gather of shared vision/text features per (image, prompt) pair must not change the answer."""
    rgb_a, rgb_b = image(2), image(3, height=40, width=90)
    prompts = ["blue sofa by the window", "bed"]
    jobs_out = detector._run_batch(
        [
            _job(rgb_a, prompts),
            _job(rgb_b, prompts[::-1]),
        ]
    )
    for rgb, job_prompts, detections in ((rgb_a, prompts, jobs_out[0]), (rgb_b, prompts[::-1], jobs_out[1])):
        for prompt in job_prompts:
            ref_scores, ref_masks, ref_boxes = reference_scores_and_masks(detector, rgb, prompt)
            got = [d for d in detections if d.prompt == prompt]
            order = torch.argsort(ref_scores, descending=True)
            np.testing.assert_allclose([d.score for d in got], ref_scores[order].numpy(), rtol=1e-4, atol=1e-6)
            ref_up = image_ops.upsample_mask_logits(ref_masks[order], rgb.shape[:2]).numpy()
            agreement = np.mean([np.mean(d.mask == m) for d, m in zip(got, ref_up, strict=True)])
            assert agreement > 0.999
            ref_px = image_ops.relative_xyxy_to_pixels(ref_boxes[order], rgb.shape[:2]).numpy()
            assert np.abs(np.array([d.box for d in got]) - ref_px).max() <= 1


def _job(rgb, prompts):
    from goalvlm.backends.sam3 import _DetectJob

    return _DetectJob(rgb=rgb, prompts=prompts, threshold=0.0)


def test_concurrent_requests_share_one_forward_pass_and_get_their_own_answers(checkpoint):
    det = Sam3Detector(str(checkpoint), device="cpu", batch_window_ms=300.0, max_batch=4)
    try:
        rgbs = [image(10 + i, height=32 + 8 * i, width=48) for i in range(4)]
        prompts = [["chair"], ["table", "mug"], ["chair"], ["refrigerator"]]
        alone = [det._run_batch([_job(rgb, p)])[0] for rgb, p in zip(rgbs, prompts, strict=True)]

        results: list[list[Detection] | None] = [None] * 4
        barrier = threading.Barrier(4)

        def worker(i: int) -> None:
            barrier.wait()
            results[i] = det.detect(rgbs[i], prompts[i], threshold=0.0)

        threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=30.0)
        assert det.batch_stats.items == 4
        assert det.batch_stats.batches < 4  # released together inside a 300 ms window
        assert det.batch_stats.largest_batch <= 4
        for i in range(4):
            got, want = results[i], alone[i]
            assert got is not None and [d.prompt for d in got] == [d.prompt for d in want]
            assert all(d.mask.shape == rgbs[i].shape[:2] for d in got)
            np.testing.assert_allclose([d.score for d in got], [d.score for d in want], rtol=1e-4, atol=1e-6)
    finally:
        det.close()
    with pytest.raises(BackendUnavailable, match="closed"):
        det.detect(image(0), ["chair"])


def test_max_batch_bounds_the_forward_pass(checkpoint):
    det = Sam3Detector(str(checkpoint), device="cpu", batch_window_ms=200.0, max_batch=2)
    try:
        threads = [threading.Thread(target=det.detect, args=(image(i), ["sofa"], 0.5)) for i in range(5)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=30.0)
        assert det.batch_stats.items == 5
        assert det.batch_stats.largest_batch <= 2
    finally:
        det.close()


def test_half_precision_path_runs_on_cpu_with_bfloat16(checkpoint):
    """The GPU path loads in half precision; bfloat16 on CPU exercises the same casts."""
    det = Sam3Detector(str(checkpoint), device="cpu", dtype="bfloat16", batch_window_ms=0.0)
    try:
        assert next(det.model.parameters()).dtype == torch.bfloat16
        detections = det.detect(image(5), ["chair"], threshold=0.0)
        assert len(detections) == NUM_QUERIES
        assert all(d.mask.dtype == bool and d.mask.shape == (48, 64) for d in detections)
    finally:
        det.close()


def test_bad_input_gives_clear_errors(detector, tmp_path):
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        detector.detect(np.zeros((8, 8), np.uint8), ["chair"])
    with pytest.raises(ValueError, match="empty"):
        detector.detect(np.zeros((0, 8, 3), np.uint8), ["chair"])
    with pytest.raises(ValueError, match="dtype"):
        detector.detect(np.zeros((8, 8, 3), np.int32), ["chair"])
    with pytest.raises(ValueError, match="at least one"):
        detector.detect(image(0), [])
    with pytest.raises(ValueError, match="non-empty"):
        detector.detect(image(0), ["chair", "  "])
    with pytest.raises(ValueError, match="list"):
        detector.detect(image(0), "chair")
    with pytest.raises(ValueError, match="threshold"):
        detector.detect(image(0), ["chair"], threshold=1.5)
    # the detector still serves after bad requests
    assert len(detector.detect(image(0), ["chair"], threshold=0.0)) == NUM_QUERIES


def test_missing_or_wrong_checkpoint_folder_is_a_clear_error_and_never_a_download(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        Sam3Detector(str(tmp_path / "nowhere"), device="cpu")
    with pytest.raises(FileNotFoundError, match="config.json"):
        Sam3Detector(str(tmp_path), device="cpu")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        Sam3Detector("", device="cpu")
    # a hub id is not a folder: refused, not fetched
    with pytest.raises(FileNotFoundError):
        Sam3Detector("facebook/sam3", device="cpu")


def test_model_without_tokenizer_is_a_clear_error(checkpoint, tmp_path):
    for name in ("config.json", "model.safetensors"):
        (tmp_path / name).write_bytes((checkpoint / name).read_bytes())
    with pytest.raises(FileNotFoundError, match="tokenizer"):
        Sam3Detector(str(tmp_path), device="cpu")


def test_a_failing_forward_pass_is_backend_unavailable_for_every_caller(checkpoint, monkeypatch):
    det = Sam3Detector(str(checkpoint), device="cpu", batch_window_ms=100.0)
    try:
        def broken(**_kwargs):
            raise RuntimeError("CUDA out of memory (simulated)")

        monkeypatch.setattr(det.model, "get_vision_features", broken)
        errors: list[Exception] = []

        def call(i: int) -> None:
            try:
                det.detect(image(i), ["chair"])
            except Exception as exc:  # collected and checked below
                errors.append(exc)

        threads = [threading.Thread(target=call, args=(i,)) for i in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=30.0)
        assert len(errors) == 3
        assert all(isinstance(e, BackendUnavailable) and "out of memory" in str(e) for e in errors)
        monkeypatch.undo()
        assert len(det.detect(image(0), ["chair"], threshold=0.0)) == NUM_QUERIES  # recovers
    finally:
        det.close()


def test_no_torchvision_anywhere():
    assert importlib.util.find_spec("torchvision") is None
    assert "torchvision" not in sys.modules
    for module in ("sam3", "image_ops", "batching"):
        source = Path(importlib.util.find_spec(f"goalvlm.backends.{module}").origin).read_text()
        assert "torchvision" not in source.replace("needs torchvision", "").replace("need torchvision", "")


def test_image_ops_mask_and_box_postprocessing():
    logits = torch.full((1, 4, 4), -5.0)
    logits[0, :2, :2] = 5.0  # top-left quarter
    up = image_ops.upsample_mask_logits(logits, (40, 40))
    assert up.shape == (1, 40, 40) and up.dtype == torch.bool
    assert up[0, :18, :18].all() and not up[0, 22:, :].any() and not up[0, :, 22:].any()
    boxes = torch.tensor([[0.25, 0.5, 0.75, 1.0], [0.9, 0.9, 0.9, 0.9], [-0.2, -1.0, 2.0, 0.1]])
    px = image_ops.relative_xyxy_to_pixels(boxes, (40, 80)).tolist()
    assert px[0] == [20, 20, 60, 40]
    assert px[1] == [72, 36, 73, 37]  # degenerate box keeps one pixel
    assert px[2] == [0, 0, 80, 4]
    assert image_ops.upsample_mask_logits(torch.zeros((0, 4, 4)), (8, 8)).shape == (0, 8, 8)


def test_image_ops_preprocessing_normalises_with_the_given_statistics():
    white = np.full((10, 30, 3), 255, np.uint8)
    pv = image_ops.preprocess_fixed_size([white, white[:5]], (8, 8), (0.5, 0.5, 0.5), (0.5, 0.5, 0.5))
    assert pv.shape == (2, 3, 8, 8)
    torch.testing.assert_close(pv, torch.ones_like(pv))
    floats = image_ops.validate_rgb(np.full((2, 2, 3), 0.5, np.float32))
    assert floats.dtype == np.uint8 and int(floats[0, 0, 0]) == 128
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        image_ops.validate_rgb(np.full((2, 2, 3), 2.0, np.float32))


def test_registry_builds_the_sam3_backend_from_config(checkpoint):
    from goalvlm.backends import make_detector
    from goalvlm.config import DetectorConfig

    det = make_detector(DetectorConfig(backend="sam3", checkpoint=str(checkpoint), device="cpu", max_batch=3))
    try:
        assert isinstance(det, Sam3Detector) and det._batcher.max_batch == 3
        assert len(det.detect(image(4), ["bed"], threshold=0.0)) == NUM_QUERIES
    finally:
        det.close()
