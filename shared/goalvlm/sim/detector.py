"""The simulated detector backend (``sim``): SAM3's answer (boxes, scores, masks for text prompts) computed
from the simulator's instance-id image, imperfect on purpose.

For every prompt and every visible instance (id > 0; ids <= 0 are structure and agents, never detected):

1. **text match** -- cosine similarity (MiniLM, ``goalvlm.text``) between the prompt and the instance's
   category name and its language description, the larger of the two;
2. **confidence** -- ``sigmoid((sim - text_midpoint) / text_width + bias + noise)``: the logistic turns the
   similarity into a detector-like confidence (synonyms ~1, related concepts such as mug / cup or sofa /
   armchair in between, unrelated ~0); ``bias`` is a persistent per-(instance, prompt) offset (some objects
   are simply hard for a detector, in every frame) and ``noise`` a per-frame one. Noise in logit space
   moves uncertain scores most and leaves clear accepts and clear rejects alone;
3. **visibility** -- the confidence is multiplied by an area factor (visible fraction of the frame,
   ``f / (f + area_half_fraction)``), a distance factor (median depth of the instance's pixels beyond
   ``near_m`` fades as ``1 / (1 + ((d - near_m) / distance_half_m)^2)``) and a per-category difficulty
   (mirrors, glass, photos, books ... are hard);
4. **misses** -- each (prompt, instance, frame) is dropped with probability
   ``miss_rate + hard_miss_gain * (1 - difficulty)``;
5. **spurious detections** -- with probability ``spurious_rate`` per prompt and frame, one other visible
   instance is returned with a low score drawn in ``[spurious_score_low, spurious_score_high]``;
6. **masks** are the instance's pixels, eroded or dilated by ``mask_jitter_px`` at random; boxes are
   the masks' bounding boxes.

Determinism: the detector is a pure function of ``(seed, instance-id image, depth, prompt)``, like a real
network is of its input: the per-frame random stream is seeded from ``seed``, a BLAKE2 hash of the id and
depth images and a hash of the prompt, and the persistent bias from ``seed``, the instance id, its
category and the prompt. So results do not depend on call order, on the other prompts of a request, or on
which worker process asks.

The detector never reports the instance's category: ``Detection.label`` is the prompt, as with SAM3.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from goalvlm.perception import Detection, GroundTruth, InstanceInfo
from goalvlm.sim.seeding import StreamSeeder

# Difficulty of a category for a text-prompted detector, in (0, 1]: the confidence is multiplied by it and
# the miss rate grows with (1 - difficulty). Reflective, transparent, thin and flat-on-a-wall things are
# where real detectors fail. Looked up by exact category name, then by any word of the name, else 1.
DEFAULT_DIFFICULTY: dict[str, float] = {
    "mirror": 0.45,
    "glass door": 0.45,
    "glass": 0.55,
    "window": 0.6,
    "photo": 0.55,
    "picture": 0.6,
    "picture frame": 0.6,
    "painting": 0.7,
    "poster": 0.65,
    "book": 0.6,
    "magazine": 0.55,
    "remote": 0.5,
    "remote control": 0.5,
    "phone": 0.55,
    "cell phone": 0.55,
    "light switch": 0.4,
    "outlet": 0.4,
    "bottle": 0.75,
    "cup": 0.75,
    "mug": 0.75,
    "vase": 0.8,
    "clock": 0.8,
    "towel": 0.75,
    "curtain": 0.8,
    "rug": 0.7,
    "mat": 0.7,
    "keyboard": 0.8,
    "shelf": 0.85,
    "plate": 0.75,
    "bowl": 0.8,
}


_BIAS_CACHE_MAX = 100_000
_BIAS_ROW_LISTS_MAX = 64  # distinct prompt lists whose bias rows are kept
_SIMILARITY_SETS_MAX = 8192  # (prompt list, visible set) pairs whose text similarities are kept (~40 MB at most)


class SimDetectorParams(BaseModel):
    """Every knob of the noise model, defaulted so that detection is realistically imperfect."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    text_midpoint: float = Field(0.68, description="cosine similarity at which the text confidence is 0.5")
    text_width: float = Field(0.06, gt=0, description="similarity units per logit unit (lower = sharper)")
    instance_bias_std: float = Field(
        0.8, ge=0, description="std (logit units) of the persistent per-(instance, prompt) confidence offset")
    frame_noise_std: float = Field(0.6, ge=0, description="std (logit units) of the per-frame confidence noise")
    area_half_fraction: float = Field(
        0.003, gt=0, description="visible fraction of the frame at which the area factor is 0.5")
    min_pixels: int = Field(3, ge=1, description="instances with fewer visible pixels are never detected")
    near_m: float = Field(3.0, ge=0, description="no distance penalty up to this median depth (m)")
    distance_half_m: float = Field(
        3.0, gt=0, description="the distance factor is 0.5 this far beyond near_m")
    default_difficulty: float = Field(1.0, gt=0, le=1, description="difficulty of categories not in the table")
    difficulty: dict[str, float] = Field(
        default_factory=lambda: dict(DEFAULT_DIFFICULTY),
        description="per-category difficulty in (0, 1], by category name (see DEFAULT_DIFFICULTY)")
    miss_rate: float = Field(0.06, ge=0, le=1, description="probability that a detectable instance is missed")
    hard_miss_gain: float = Field(
        0.35, ge=0, le=1, description="extra miss probability per unit of (1 - difficulty)")
    spurious_rate: float = Field(
        0.03, ge=0, le=1, description="probability per prompt and frame of one detection on an unrelated instance")
    spurious_score_low: float = Field(0.2, ge=0, le=1, description="lowest score of a spurious detection")
    spurious_score_high: float = Field(0.45, ge=0, le=1, description="highest score of a spurious detection")
    mask_jitter_px: int = Field(1, ge=0, description="masks are eroded or dilated by up to this many pixels")
    use_description: bool = Field(
        True, description="match prompts against instance descriptions as well as category names")

    def difficulty_of(self, category: str) -> float:
        name = " ".join(category.lower().replace("_", " ").split())
        if name in self.difficulty:
            return self.difficulty[name]
        by_word = [self.difficulty[w] for w in name.split() if w in self.difficulty]
        return min(by_word) if by_word else self.default_difficulty


@dataclass(frozen=True)
class _Visible:
    instance_id: int
    info: InstanceInfo
    pixels: int
    median_depth: float | None


class _PromptKey(NamedTuple):
    """What a prompt contributes to every frame: pure functions of its text."""

    digest: int  # seeds its noise and mask streams
    seed_words: np.ndarray  # the digest as SeedSequence words
    embedding: np.ndarray  # float64


def _seed_words(*values: int) -> np.ndarray:
    """The entropy ``np.random.SeedSequence`` makes of a list of non-negative ints (each split into 32-bit
    words, least significant first), as one uint32 array: seeding from it gives the very same stream, without
    numpy converting the Python ints again for every prompt of every frame."""
    words = []
    for value in values:
        value = int(value)
        if value < 0:
            raise ValueError(f"seed values must be >= 0, got {value}")
        while True:
            words.append(value & 0xFFFFFFFF)
            value >>= 32
            if value == 0:
                break
    return np.array(words, dtype=np.uint32)


def _stable_hash(*parts: bytes | str) -> int:
    digest = hashlib.blake2b(digest_size=8)
    for part in parts:
        digest.update(part.encode() if isinstance(part, str) else part)
        digest.update(b"\x1f")
    return int.from_bytes(digest.digest(), "little")


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _box(mask: np.ndarray) -> tuple[int, int, int, int]:
    x, y, w, h = cv2.boundingRect(mask.astype(np.uint8))
    return (int(x), int(y), int(x + w), int(y + h))


class SimDetector:
    """``goalvlm.perception.Detector`` over simulator ground truth (see the module docstring)."""

    name = "sim"

    def __init__(self, params: SimDetectorParams | None = None, encoder=None, seed: int = 0) -> None:
        self.params = params or SimDetectorParams()
        if self.params.spurious_score_low > self.params.spurious_score_high:
            raise ValueError("spurious_score_low must not exceed spurious_score_high")
        if int(seed) < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self._encoder = encoder
        self.seed = int(seed)
        self._bias_cache: dict[tuple[int, str, str], float] = {}
        # per prompt, kept because a policy asks for the same ~65 prompts every frame
        self._prompt_cache: dict[str, _PromptKey] = {}
        # per prompt list, per (instance, category): the row of biases (see _bias_matrix)
        self._bias_rows: dict[tuple[str, ...], dict[tuple[int, str], np.ndarray]] = {}
        # per (prompt list, visible set: the instances' texts in id order): the (prompts, instances) text
        # similarities; consecutive frames mostly see the same instances (see _similarities)
        self._similarity_sets: dict[tuple[tuple[str, ...], tuple], np.ndarray] = {}

    @property
    def encoder(self):
        if self._encoder is None:
            from goalvlm.text import get_text_encoder

            self._encoder = get_text_encoder()  # loaded on first use: construction stays cheap
        return self._encoder

    def warmup(self) -> None:
        """Load the text encoder now (seconds of torch start-up), so a server is ready only when its first
        answer comes as fast as the others, and a client's first request does not time out."""
        self.encoder.encode(["chair"])

    # -- helpers -------------------------------------------------------------------------------------------
    def _visible(self, gt: GroundTruth) -> list[_Visible]:
        ids = gt.instance_ids
        flat = ids.ravel()
        positive = flat[flat > 0]
        if positive.size == 0:
            return []
        present, counts = np.unique(positive, return_counts=True)
        depth = None if gt.depth is None else np.asarray(gt.depth, dtype=np.float32).ravel()
        visible = []
        for iid, n in zip(present.tolist(), counts.tolist(), strict=True):
            info = gt.instances.get(int(iid))
            if info is None or n < self.params.min_pixels:
                continue  # an id the scene does not describe cannot be matched to text
            median = None
            if depth is not None:
                d = depth[flat == iid]
                d = d[np.isfinite(d) & (d > 0)]
                median = float(np.median(d)) if d.size else None
            visible.append(_Visible(int(iid), info, int(n), median))
        return visible

    def _instance_texts(self, visible: list[_Visible]) -> tuple[np.ndarray, list[int], np.ndarray | None]:
        """The visible instances' category and description embeddings (float64), once per visible set."""
        categories = np.asarray(self.encoder.encode([v.info.category for v in visible]), dtype=np.float64)
        described = []
        if self.params.use_description:
            described = [i for i, v in enumerate(visible) if v.info.description.strip()]
        descriptions = None
        if described:
            descriptions = np.asarray(
                self.encoder.encode([visible[i].info.description for i in described]), dtype=np.float64)
        return categories, described, descriptions

    def _text_similarity(self, prompt: str, texts: tuple[np.ndarray, list[int], np.ndarray | None]) -> np.ndarray:
        # one prompt at a time and in float64: a batched matrix product rounds differently with the batch
        # shape, which would make a prompt's scores depend on the other prompts of the request
        categories, described, descriptions = texts
        prompt_emb = self._prompt(prompt).embedding
        sims = categories @ prompt_emb
        if descriptions is not None:
            sims[described] = np.maximum(sims[described], descriptions @ prompt_emb)
        return sims

    def _similarities(self, visible: list[_Visible], prompts: list[str]) -> np.ndarray:
        """``(prompts, instances)`` text similarities, each row exactly ``_text_similarity`` of its prompt.
        The same visible set (same texts in the same order) gives the same matrices and so the very same
        numbers: it is computed once per set and prompt list, and kept."""
        use_description = self.params.use_description
        key = (tuple(prompts),
               tuple((v.info.category, v.info.description if use_description else "") for v in visible))
        sims = self._similarity_sets.get(key)
        if sims is None:
            if len(self._similarity_sets) >= _SIMILARITY_SETS_MAX:
                self._similarity_sets.clear()  # recomputed identically on demand: a cache, not state
            texts = self._instance_texts(visible)
            sims = np.stack([self._text_similarity(prompt, texts) for prompt in prompts])
            sims.setflags(write=False)
            self._similarity_sets[key] = sims
        return sims

    def _prompt(self, prompt: str) -> _PromptKey:
        key = self._prompt_cache.get(prompt)
        if key is None:
            if len(self._prompt_cache) >= _BIAS_CACHE_MAX:
                self._prompt_cache.clear()
            digest = _stable_hash(prompt)
            key = _PromptKey(digest, _seed_words(digest),
                             np.asarray(self.encoder.encode([prompt])[0], dtype=np.float64))
            self._prompt_cache[prompt] = key
        return key

    def _bias(self, iid: int, category: str, prompt: str, seed: int) -> float:
        key = (seed, iid, category, prompt)
        if key not in self._bias_cache:
            if len(self._bias_cache) >= _BIAS_CACHE_MAX:
                self._bias_cache.clear()  # recomputed identically on demand: a cache, not state
            rng = np.random.default_rng([seed, 1, iid, _stable_hash(category, prompt)])
            self._bias_cache[key] = float(rng.normal(0.0, self.params.instance_bias_std))
        return self._bias_cache[key]

    def _bias_matrix(self, visible: list[_Visible], prompts: list[str], seed: int) -> np.ndarray:
        """``(prompts, instances)`` persistent biases: one cached row per instance for this prompt list (a
        policy sends the same list every frame), each entry exactly ``_bias`` of its pair."""
        key = (seed, *prompts)
        rows = self._bias_rows.get(key)
        if rows is None:
            if len(self._bias_rows) >= _BIAS_ROW_LISTS_MAX:
                self._bias_rows.clear()
            rows = self._bias_rows[key] = {}
        out = np.empty((len(prompts), len(visible)))
        for j, v in enumerate(visible):
            row = rows.get((v.instance_id, v.info.category))
            if row is None:
                row = np.array([self._bias(v.instance_id, v.info.category, prompt, seed) for prompt in prompts])
                rows[(v.instance_id, v.info.category)] = row
            out[:, j] = row
        return out

    def _visibility(self, v: _Visible, frame_pixels: int) -> float:
        p = self.params
        fraction = v.pixels / frame_pixels
        area = fraction / (fraction + p.area_half_fraction)
        distance = 1.0
        if v.median_depth is not None:
            excess = max(0.0, v.median_depth - p.near_m) / p.distance_half_m
            distance = 1.0 / (1.0 + excess * excess)
        return area * distance * p.difficulty_of(v.info.category)

    def _mask(self, ids: np.ndarray, iid: int, rng: np.random.Generator) -> np.ndarray:
        mask = ids == iid
        k = self.params.mask_jitter_px
        if k > 0:
            op = rng.integers(-1, 2)  # erode, keep, dilate
            if op != 0:
                kernel = np.ones((2 * k + 1, 2 * k + 1), np.uint8)
                fn = cv2.dilate if op > 0 else cv2.erode
                jittered = fn(mask.astype(np.uint8), kernel).astype(bool)
                if jittered.any():
                    mask = jittered
        return mask

    # -- the Detector protocol ------------------------------------------------------------------------------
    def detect(
        self,
        rgb: np.ndarray | None,
        prompts: list[str],
        threshold: float = 0.3,
        ground_truth: GroundTruth | None = None,
    ) -> list[Detection]:
        """Detections with score >= ``threshold`` for every prompt, best first within a prompt."""
        if ground_truth is None:
            raise ValueError(
                "the sim detector answers from simulator ground truth: pass ground_truth (instance ids, "
                "instances, depth); for real images use the sam3 backend")
        if isinstance(prompts, str):
            raise ValueError("prompts must be a list of strings, not one string")
        if any(not isinstance(p, str) or not p.strip() for p in prompts):
            raise ValueError(f"every prompt must be a non-empty string, got {prompts!r}")
        if not (math.isfinite(threshold) and 0.0 <= threshold <= 1.0):
            raise ValueError(f"threshold must be in [0, 1], got {threshold}")
        ids = np.asarray(ground_truth.instance_ids)
        if ids.ndim != 2 or ids.size == 0 or not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(f"instance_ids must be a non-empty (H, W) integer image, got {ids.dtype} {ids.shape}")
        if ground_truth.depth is not None and np.shape(ground_truth.depth) != ids.shape:
            raise ValueError(f"depth {np.shape(ground_truth.depth)} does not match instance ids {ids.shape}")
        if rgb is not None and np.shape(rgb)[:2] != ids.shape:
            raise ValueError(f"rgb {np.shape(rgb)[:2]} does not match instance ids {ids.shape}")
        if not prompts:
            return []
        visible = self._visible(ground_truth)
        if not visible:
            return []

        p = self.params
        # the world's own seed where the frame carries one: the noise is then the same in process and over HTTP
        seed = self.seed if ground_truth.noise_seed is None else int(ground_truth.noise_seed)
        ids = np.ascontiguousarray(ids)
        frame_parts = [ids.tobytes(), str(ids.shape)]
        if ground_truth.depth is not None:
            frame_parts.append(np.ascontiguousarray(ground_truth.depth, dtype=np.float32).tobytes())
        frame_key = _stable_hash(*frame_parts)
        visibility = np.array([self._visibility(v, ids.size) for v in visible])
        miss_prob = np.array([min(1.0, p.miss_rate + p.hard_miss_gain * (1.0 - p.difficulty_of(v.info.category)))
                              for v in visible])

        # the similarities first: a text's embedding depends (in the last digits) on the batch it is first
        # encoded in, and this keeps the order of first encodings (instance texts, then each prompt alone)
        sims = self._similarities(visible, prompts)
        keys = [self._prompt(prompt) for prompt in prompts]
        # every prompt keeps its own random stream, seeded by (frame, prompt) alone and drawn in full, so a
        # prompt's outcome depends neither on the other prompts of the request nor on the other instances;
        # only the arithmetic after the draws runs over all prompts at once
        num_prompts, num_visible = len(prompts), len(visible)
        noise = np.empty((num_prompts, num_visible))
        missed = np.empty((num_prompts, num_visible), bool)
        spurious = np.empty((num_prompts, 3))  # draw, pick, score
        # the streams of np.random.default_rng([seed, 2, frame_key, prompt hash]) (the words of a list of ints
        # are its values' words one after the other), seeded all at once (goalvlm.sim.seeding); a seeder per
        # call, so concurrent requests of a server never share a generator
        frame_words = _seed_words(seed, 2, frame_key)
        streams = StreamSeeder().streams([np.concatenate((frame_words, key.seed_words)) for key in keys])
        for k, rng in enumerate(streams):
            noise[k] = rng.normal(0.0, p.frame_noise_std, size=num_visible)
            missed[k] = rng.random(num_visible) < miss_prob
            spurious[k] = rng.random(3)
        bias = self._bias_matrix(visible, prompts, seed)
        confidence = _sigmoid((sims - p.text_midpoint) / p.text_width + bias + noise)
        scores = np.where(missed, 0.0, confidence * visibility)
        for k in np.flatnonzero(spurious[:, 0] < p.spurious_rate):
            # among instances the prompt does not fit, so the draw is the same at any threshold
            candidates = np.flatnonzero(scores[k] < p.spurious_score_low)
            if candidates.size:
                j = candidates[int(spurious[k, 1] * candidates.size)]
                scores[k, j] = p.spurious_score_low + spurious[k, 2] * (p.spurious_score_high - p.spurious_score_low)
        detections: list[Detection] = []
        # most prompts fit nothing in view: only the others seed a mask stream
        for k in np.flatnonzero(((scores >= threshold) & (scores > 0.0)).any(axis=1)):
            prompt = prompts[k]
            mask_rng = np.random.default_rng(_seed_words(seed, 3, frame_key, keys[k].digest))
            for j in np.argsort(-scores[k], kind="stable"):
                score = float(scores[k, j])
                if score < threshold or score <= 0.0:
                    break
                mask = self._mask(ids, visible[j].instance_id, mask_rng)
                detections.append(Detection(prompt=prompt, score=score, box=_box(mask), mask=mask, label=prompt))
        return detections
