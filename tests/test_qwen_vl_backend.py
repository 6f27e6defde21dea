"""The ``transformers`` reasoner end-to-end on a tiny randomly initialised Qwen2.5-VL.

A byte-level BPE tokenizer (with the Qwen vision and chat special tokens) and a two-layer model are built
here from a small config, saved to a temporary folder and loaded back through ``QwenVLReasoner``. A random
model writes garbage, so the chain must end degraded -- after really running preprocessing, image-token
expansion and generation.
"""

from __future__ import annotations

import importlib.util
import json
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from goalvlm.backends import image_ops, prompt_chain
from goalvlm.backends.qwen_vl import QwenVLReasoner
from goalvlm.perception import BackendUnavailable, FrontierQuery, Reasoner, ReasonRequest

SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>",
            "<|video_pad|>"]
PATCH, MERGE, TEMPORAL = 14, 2, 2
MAX_PIXELS = 112 * 112

# a Qwen-style ChatML template written for this test (the real checkpoints ship their own)
CHATML_TEMPLATE = (
    "{% for m in messages %}<|im_start|>{{ m['role'] }}\n"
    "{% if m['content'] is string %}{{ m['content'] }}{% else %}{% for p in m['content'] %}"
    "{% if p['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>{% else %}{{ p['text'] }}{% endif %}"
    "{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def build_tiny_qwen_checkpoint(folder: Path) -> Path:
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    tokenizer = Tokenizer(models.BPE())
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=400, special_tokens=SPECIALS, initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    corpus = ["the kitchen has a refrigerator and a stove", '{"caption": "a room", "frontier_scores": {"1": 0.5}}',
              "frontier bedroom living room hallway gate room_type probabilities"]
    tokenizer.train_from_iterator(corpus * 5, trainer=trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tokenizer, eos_token="<|im_end|>", pad_token="<|endoftext|>")
    fast.save_pretrained(folder)
    ids = {token: fast.convert_tokens_to_ids(token) for token in SPECIALS}

    torch.manual_seed(0)
    config = Qwen2_5_VLConfig(
        text_config={
            "vocab_size": len(fast), "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1,
            "num_attention_heads": 2, "num_key_value_heads": 1, "max_position_embeddings": 2048,
            "rope_parameters": {"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [2, 3, 3]},
            "bos_token_id": ids["<|endoftext|>"], "eos_token_id": ids["<|im_end|>"],
            "pad_token_id": ids["<|endoftext|>"],
        },
        vision_config={
            "depth": 2, "hidden_size": 32, "intermediate_size": 64, "num_heads": 2, "out_hidden_size": 32,
            "patch_size": PATCH, "spatial_merge_size": MERGE, "temporal_patch_size": TEMPORAL, "window_size": 56,
            "fullatt_block_indexes": [1],
        },
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
    )
    Qwen2_5_VLForConditionalGeneration(config).eval().save_pretrained(folder)
    (folder / "preprocessor_config.json").write_text(
        json.dumps({"min_pixels": 56 * 56, "max_pixels": MAX_PIXELS, "image_mean": list(image_ops.CLIP_IMAGE_MEAN),
                    "image_std": list(image_ops.CLIP_IMAGE_STD)})
    )
    return folder


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return build_tiny_qwen_checkpoint(tmp_path_factory.mktemp("tiny-qwen2.5-vl"))


@pytest.fixture(scope="module")
def reasoner(checkpoint) -> QwenVLReasoner:
    return QwenVLReasoner(str(checkpoint), device="cpu", max_new_tokens=12)


def frame(seed: int = 0, height: int = 60, width: int = 100) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(height, width, 3), dtype=np.uint8)


def request(rgb: np.ndarray | None = None) -> ReasonRequest:
    return ReasonRequest(
        goal="refrigerator",
        frontiers=[FrontierQuery(1, 2.0, 0.3, ["stove"]), FrontierQuery(4, 5.5, -1.2, []),
                   FrontierQuery(7, 3.1, 2.9, ["bed"])],
        rgb=rgb,
        visible_labels=["table"],
        history=["turned left"],
    )


def test_random_model_runs_the_real_path_and_degrades_instead_of_crashing(reasoner):
    assert isinstance(reasoner, Reasoner) and reasoner.name == "transformers"
    assert (reasoner.min_pixels, reasoner.max_pixels) == (56 * 56, MAX_PIXELS)  # read from the checkpoint

    result = reasoner.reason(request(frame()))
    assert result.backend == "transformers"
    assert result.degraded is True and "malformed" in result.reason
    assert result.frontier_scores == pytest.approx({1: 1 / 3, 4: 1 / 3, 7: 1 / 3})
    assert sum(result.frontier_scores.values()) == pytest.approx(1.0)

    # a 60x100 frame becomes 56x112 -> 4 x 8 patches of 14 px -> 2 x 4 merged tokens
    gen = reasoner.last_generation
    assert gen["image_grid_thw"] == [[1, 4, 8]]
    assert gen["pixel_values_shape"] == (32, 3 * TEMPORAL * PATCH * PATCH)
    assert gen["image_tokens"] == 32 // MERGE**2
    assert 0 < gen["new_tokens"] <= 12


def test_image_tokens_sit_between_vision_start_and_end(reasoner):
    rgb = frame(1, 90, 50)
    pixel_values, grid = reasoner.vision_inputs(rgb)
    messages = prompt_chain.build_messages(request(rgb), image="placeholder")
    ids = reasoner.prompt_ids(messages, grid)[0].tolist()
    n_tokens = int(grid.prod()) // MERGE**2
    start = ids.index(reasoner.vision_start_id)
    assert ids[start + 1: start + 1 + n_tokens] == [reasoner.image_token_id] * n_tokens
    assert ids[start + 1 + n_tokens] == reasoner.vision_end_id
    assert ids.count(reasoner.image_token_id) == n_tokens
    assert pixel_values.shape == (int(grid.prod()), 3 * TEMPORAL * PATCH * PATCH)
    # the model accepts exactly this pairing of token count and features
    with torch.inference_mode():
        out = reasoner.model(input_ids=torch.tensor([ids]), pixel_values=pixel_values, image_grid_thw=grid)
    assert out.logits.shape[:2] == (1, len(ids))


def test_chain_mode_runs_each_stage_with_and_without_the_image(checkpoint):
    reasoner = QwenVLReasoner(str(checkpoint), device="cpu", max_new_tokens=6, mode="chain")
    calls: list[bool] = []
    original = reasoner.complete

    def spy(messages, vision=None):
        calls.append(vision is not None)
        return original(messages, vision)

    reasoner.complete = spy
    result = reasoner.reason(request(frame()))
    assert result.degraded and result.backend == "transformers"
    assert calls and calls[0] is True  # the caption stage sees the frame
    # garbage output fails the first stage twice (one repair retry), then the chain stops
    assert len(calls) == 2


def test_request_without_an_image_runs_text_only(reasoner):
    result = reasoner.reason(request(None))
    assert result.degraded and set(result.frontier_scores) == {1, 4, 7}
    assert reasoner.last_generation["pixel_values_shape"] is None
    assert reasoner.last_generation["image_tokens"] == 0


def test_a_well_formed_reply_is_decoded_and_parsed(reasoner, monkeypatch):
    """Generation is swapped for one that writes a valid answer, to check decoding and parsing."""
    answer = json.dumps({
        "caption": "a kitchen with a stove", "room_type": "kitchen",
        "room_probabilities": {"kitchen": 0.8, "hallway": 0.2}, "gate": 0.9,
        "frontier_scores": {"1": 0.6, "4": 0.1, "7": 0.3},
    })
    answer_ids = reasoner.tokenizer(answer, add_special_tokens=False).input_ids

    def scripted_generate(input_ids, **kwargs):
        assert kwargs["pixel_values"].shape[0] == int(kwargs["image_grid_thw"].prod())
        tail = torch.tensor([answer_ids + [reasoner._stop_ids[0]]])
        return torch.cat([input_ids, tail], dim=1)

    monkeypatch.setattr(reasoner.model, "generate", scripted_generate)
    result = reasoner.reason(request(frame()))
    assert not result.degraded and result.backend == "transformers"
    assert result.room_type == "kitchen" and result.gate == pytest.approx(0.9)
    assert result.frontier_scores == pytest.approx({1: 0.6, 4: 0.1, 7: 0.3})
    assert result.caption == "a kitchen with a stove"


def test_chat_template_and_chatml_fallback_agree(reasoner, monkeypatch):
    messages = prompt_chain.build_messages(request(frame()), image="placeholder")
    fallback = reasoner.render_chat(messages)
    assert fallback.endswith("<|im_start|>assistant\n")
    assert fallback.count("<|vision_start|><|image_pad|><|vision_end|>") == 1
    monkeypatch.setattr(reasoner.tokenizer, "chat_template", CHATML_TEMPLATE, raising=False)
    assert reasoner.render_chat(messages) == fallback


def test_patchify_matches_the_transformers_qwen2_vl_layout():
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil, smart_resize

    for h, w in [(60, 100), (480, 640), (31, 500), (1000, 30), (56, 56), (4000, 3000)]:
        assert image_ops.qwen_target_size(h, w, 28, 56 * 56, 28 * 28 * 1280) == smart_resize(
            h, w, 28, 56 * 56, 28 * 28 * 1280
        )
    rgb = frame(3, 56, 84)  # already a multiple of 28: no resampling differences
    reference = Qwen2VLImageProcessorPil(min_pixels=56 * 56, max_pixels=MAX_PIXELS)(images=[rgb], return_tensors="pt")
    ours, grid = image_ops.qwen_vision_inputs(rgb, PATCH, MERGE, TEMPORAL, 56 * 56, MAX_PIXELS)
    assert grid.tolist() == reference["image_grid_thw"].tolist() == [[1, 4, 6]]
    torch.testing.assert_close(ours, reference["pixel_values"].float(), atol=1e-5, rtol=1e-5)


def test_concurrent_callers_are_served_one_at_a_time(reasoner):
    results = [None, None]

    def call(i: int) -> None:
        results[i] = reasoner.reason(request(frame(i)))

    threads = [threading.Thread(target=call, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60.0)
    assert all(r is not None and r.degraded for r in results)


def test_generation_failure_is_backend_unavailable(reasoner, monkeypatch):
    def broken(**_kwargs):
        raise RuntimeError("CUDA out of memory (simulated)")

    monkeypatch.setattr(reasoner.model, "generate", broken)
    with pytest.raises(BackendUnavailable, match="out of memory"):
        reasoner.reason(request(frame()))


def test_bad_input_and_missing_checkpoints_are_clear_errors(reasoner, tmp_path):
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        reasoner.reason(request(np.zeros((10, 10), np.uint8)))
    with pytest.raises(ValueError, match="aspect ratio"):
        reasoner.vision_inputs(np.zeros((1, 400, 3), np.uint8))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        QwenVLReasoner(str(tmp_path / "missing"), device="cpu")
    with pytest.raises(FileNotFoundError, match="config.json"):
        QwenVLReasoner(str(tmp_path), device="cpu")
    with pytest.raises(ValueError, match="max_new_tokens"):
        QwenVLReasoner(str(tmp_path), device="cpu", max_new_tokens=0)
    with pytest.raises(ValueError, match="mode"):
        QwenVLReasoner(str(tmp_path), device="cpu", mode="sometimes")


def test_no_torchvision_anywhere():
    assert importlib.util.find_spec("torchvision") is None
    assert "torchvision" not in sys.modules
    source = Path(importlib.util.find_spec("goalvlm.backends.qwen_vl").origin).read_text()
    assert "import torchvision" not in source and "from torchvision" not in source


def test_a_chat_template_that_loses_the_image_is_a_backend_error(reasoner, monkeypatch):
    text_only = CHATML_TEMPLATE.replace("<|vision_start|><|image_pad|><|vision_end|>", "")
    monkeypatch.setattr(reasoner.tokenizer, "chat_template", text_only, raising=False)
    with pytest.raises(BackendUnavailable, match="image slots"):
        reasoner.reason(request(frame()))


def test_registry_builds_the_transformers_backend_from_config(checkpoint):
    from goalvlm.backends import make_reasoner
    from goalvlm.config import ReasonerConfig

    reasoner = make_reasoner(ReasonerConfig(backend="transformers", checkpoint=str(checkpoint), device="cpu"))
    assert isinstance(reasoner, QwenVLReasoner) and reasoner.device.type == "cpu"
