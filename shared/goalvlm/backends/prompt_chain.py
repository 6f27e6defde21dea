"""The reasoner's structured prompt chain, shared by every VLM backend (``openai``, ``transformers``).

The paper's chain has four stages: (1) scene caption, (2) room-type classification, (3) perception
gating, (4) multi-frontier ranking. The wording lives in versioned template files
(``goalvlm/prompts/reasoner_v1.yaml``), never in code. A backend either runs the four stages one after
the other (``STAGES``, each stage sees the answers of the earlier ones) or asks for all four at once
(stage ``"all"``, one model call).

Stable interface (other backends call these; keep the signatures):

``load_templates(version: str = "reasoner_v1") -> PromptTemplates``
    The parsed template file (cached). ``PromptTemplates.room_types`` maps room name -> phrasing.

``build_messages(request: ReasonRequest, stage: str = "all", *, previous: dict | None = None,
               image: str = "data_url", templates: PromptTemplates | None = None,
               max_frontiers: int = 4, error: str | None = None, jpeg_quality: int = 90) -> list[dict]``
    OpenAI-style chat messages ``[{"role": "system", "content": str}, {"role": "user", "content":
    [parts]}]``. ``stage`` is one of ``"caption" | "room" | "gate" | "rank" | "all"``. ``previous`` holds
    the parsed answers of earlier stages (keys ``caption``, ``room_type`` ...). ``image`` says how the RGB
    frame is attached when the request has one and the stage takes images: ``"data_url"`` (an
    ``{"type": "image_url", "image_url": {"url": "data:image/jpeg;base64,..."}}`` part, for
    OpenAI-compatible endpoints), ``"placeholder"`` (an ``{"type": "image"}`` part, for Hugging Face
    chat templates such as Qwen2.5-VL's: pass ``request.rgb`` to the processor yourself) or ``"none"``.
    ``error`` (the message of a :class:`MalformedReply`) appends the repair instruction for the retry.

``stage_takes_image(stage: str, templates: PromptTemplates | None = None) -> bool``

``parse_stage_reply(text: str, stage: str, request: ReasonRequest, templates=None) -> dict``
    The validated JSON answer of one stage, as a dict with that stage's keys. Raises MalformedReply.

``assemble_result(parts: dict, request: ReasonRequest, backend: str, templates=None) -> ReasonResult``
    Merge the answers of all stages into a ``ReasonResult`` (room probabilities and frontier scores
    normalised to sum to 1; frontier scores cover exactly the request's frontiers).

``parse_reply(text: str, request: ReasonRequest, backend: str = "vlm", templates=None) -> ReasonResult``
    ``assemble_result(parse_stage_reply(text, "all", request), request, backend)``.

``degraded_result(request: ReasonRequest, backend: str, reason: str) -> ReasonResult``
    What a backend answers when the model's output stays unusable: uniform frontier scores, gate 0.5,
    ``degraded=True`` and the reason.

``run_chain(request, complete, *, mode="all", backend="vlm", image="data_url", templates=None,
          max_frontiers=4, retries=1) -> ReasonResult``
    Drive the whole chain over any ``complete(messages) -> str`` function (one model call), with one
    repair retry per stage on malformed output, degrading when it still fails.
"""

from __future__ import annotations

import json
import math
import re
import string
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from goalvlm.perception import ReasonRequest, ReasonResult

STAGES: tuple[str, ...] = ("caption", "room", "gate", "rank")
ALL_STAGE = "all"
PROMPTS_DIR = Path(__file__).resolve().parent.parent / "prompts"
DEFAULT_VERSION = "reasoner_v1"


class MalformedReply(ValueError):
    """The model's reply is not the JSON the stage asks for; the message says what is wrong."""


@dataclass(frozen=True)
class PromptTemplates:
    version: str
    room_types: dict[str, str]
    image_stages: frozenset[str]
    system: str
    stage_prompts: dict[str, str]
    stage_outputs: dict[str, str]
    output_instruction: str
    repair: str
    image_note: str
    no_image_note: str


@lru_cache(maxsize=8)
def load_templates(version: str = DEFAULT_VERSION) -> PromptTemplates:
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", version):
        raise ValueError(f"bad template version {version!r}")
    path = PROMPTS_DIR / f"{version}.yaml"
    if not path.exists():
        known = sorted(p.stem for p in PROMPTS_DIR.glob("*.yaml"))
        raise ValueError(f"unknown prompt template version {version!r}; known: {known}")
    raw = yaml.safe_load(path.read_text())
    stages = raw["stages"]
    missing = [s for s in (*STAGES, ALL_STAGE) if s not in stages]
    if missing:
        raise ValueError(f"template {version} lacks stages {missing}")
    return PromptTemplates(
        version=str(raw.get("version", version)),
        room_types={str(k).strip().lower(): str(v) for k, v in raw["room_types"].items()},
        image_stages=frozenset(raw.get("image_stages", [])),
        system=raw["system"].strip(),
        stage_prompts={name: spec["prompt"].strip() for name, spec in stages.items()},
        stage_outputs={name: spec["output"].strip() for name, spec in stages.items()},
        output_instruction=raw["output_instruction"].strip(),
        repair=raw["repair"].strip(),
        image_note=raw["image_note"].strip(),
        no_image_note=raw["no_image_note"].strip(),
    )


def _check_stage(stage: str) -> None:
    if stage not in (*STAGES, ALL_STAGE):
        raise ValueError(f"unknown stage {stage!r}; expected one of {(*STAGES, ALL_STAGE)}")


def stage_takes_image(stage: str, templates: PromptTemplates | None = None) -> bool:
    _check_stage(stage)
    return stage in (templates or load_templates()).image_stages


def _bearing_words(bearing_rad: float) -> str:
    deg = math.degrees(math.atan2(math.sin(bearing_rad), math.cos(bearing_rad)))
    if abs(deg) < 10:
        return f"straight ahead ({deg:+.0f} deg)"
    if abs(deg) > 170:
        return f"behind ({deg:+.0f} deg)"
    side = "left" if deg > 0 else "right"
    return f"{abs(deg):.0f} deg to the {side}"


def frontier_table(request: ReasonRequest, max_frontiers: int = 4) -> str:
    if not request.frontiers:
        return "(no frontiers: nothing left to rank)"
    lines = []
    for f in request.frontiers[:max_frontiers]:
        near = ", ".join(f.landmarks) if f.landmarks else "nothing mapped nearby yet (unexplored)"
        lines.append(f"- frontier {f.frontier_id}: {f.distance_m:.1f} m away, {_bearing_words(f.bearing_rad)}; "
                     f"mapped nearby: {near}")
    return "\n".join(lines)


def _fill(template: str, values: dict[str, str]) -> str:
    return string.Template(template).safe_substitute(values)


def build_messages(
    request: ReasonRequest,
    stage: str = ALL_STAGE,
    *,
    previous: dict[str, Any] | None = None,
    image: str = "data_url",
    templates: PromptTemplates | None = None,
    max_frontiers: int = 4,
    error: str | None = None,
    jpeg_quality: int = 90,
) -> list[dict[str, Any]]:
    _check_stage(stage)
    if image not in ("data_url", "placeholder", "none"):
        raise ValueError(f"image must be data_url, placeholder or none, got {image!r}")
    t = templates or load_templates()
    prev = previous or {}
    attach = request.rgb is not None and image != "none" and stage in t.image_stages
    frontiers = request.frontiers[:max_frontiers]
    values = {
        "goal": request.goal,
        "image_note": t.image_note if attach else t.no_image_note,
        "visible_labels": ", ".join(request.visible_labels) if request.visible_labels else "none",
        "room_list": ", ".join(t.room_types),
        "frontier_table": frontier_table(request, max_frontiers),
        "frontier_ids": ", ".join(str(f.frontier_id) for f in frontiers) if frontiers else "none",
        "history": "; ".join(request.history[-8:]) if request.history else "none",
        "caption": str(prev.get("caption", "unknown")),
        "room_type": str(prev.get("room_type", "unknown")),
    }
    text = _fill(t.stage_prompts[stage], values)
    values["output"] = t.stage_outputs[stage]
    text += "\n\n" + _fill(t.output_instruction, values)
    if error:
        text += "\n\n" + _fill(t.repair, {"error": error})
    parts: list[dict[str, Any]] = []
    if attach:
        if image == "data_url":
            from goalvlm.codec import image_data_url

            parts.append({"type": "image_url", "image_url": {"url": image_data_url(request.rgb, "jpeg", jpeg_quality)}})
        else:
            parts.append({"type": "image"})
    parts.append({"type": "text", "text": text})
    return [{"role": "system", "content": t.system}, {"role": "user", "content": parts}]


# --- parsing ------------------------------------------------------------------------------------------------

_FENCE = re.compile(r"```(?:json)?\s*(.*?)```", re.DOTALL | re.IGNORECASE)


def _extract_json(text: str) -> dict[str, Any]:
    """The first JSON object in a reply; tolerates code fences and prose around it."""
    if not isinstance(text, str) or not text.strip():
        raise MalformedReply("the reply is empty")
    candidates = [m.group(1) for m in _FENCE.finditer(text)] + [text]
    decoder = json.JSONDecoder()
    for cand in candidates:
        for start in (i for i, ch in enumerate(cand) if ch == "{"):
            try:
                obj, _ = decoder.raw_decode(cand, start)
            except json.JSONDecodeError:
                continue
            if isinstance(obj, dict):
                return obj
    raise MalformedReply("the reply holds no JSON object")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="ignore")


class _Caption(_Strict):
    caption: str = Field(min_length=1)


class _Room(_Strict):
    room_type: str = Field(min_length=1)
    room_probabilities: dict[str, float] = Field(default_factory=dict)

    @field_validator("room_probabilities")
    @classmethod
    def _non_negative(cls, v: dict[str, float]) -> dict[str, float]:
        for k, p in v.items():
            if not math.isfinite(p) or p < 0:
                raise ValueError(f"room probability of {k!r} must be a finite number >= 0, got {p}")
        return v


class _Gate(_Strict):
    gate: float = Field(ge=0.0, le=1.0)


class _Rank(_Strict):
    # {"3": 0.5, ...} or [{"id": 3, "score": 0.5}, ...] -- models produce both
    frontier_scores: dict[str, float] | list[dict[str, Any]]


_STAGE_MODELS: dict[str, tuple[type[_Strict], ...]] = {
    "caption": (_Caption,),
    "room": (_Room,),
    "gate": (_Gate,),
    "rank": (_Rank,),
    ALL_STAGE: (_Caption, _Room, _Gate, _Rank),
}


def _frontier_scores(raw: dict[str, float] | list[dict[str, Any]], request: ReasonRequest,
                     max_frontiers: int) -> dict[int, float]:
    pairs: list[tuple[Any, Any]]
    if isinstance(raw, dict):
        pairs = list(raw.items())
    else:
        pairs = []
        for item in raw:
            fid = item.get("id", item.get("frontier_id"))
            score = item.get("score", item.get("probability"))
            pairs.append((fid, score))
    given: dict[int, float] = {}
    for fid, score in pairs:
        try:
            key = int(str(fid).strip().removeprefix("frontier").strip())
            value = float(score)
        except (TypeError, ValueError):
            raise MalformedReply(f"frontier score {fid!r}: {score!r} is not an id with a number") from None
        if not math.isfinite(value) or value < 0:
            raise MalformedReply(f"frontier {key} has score {value}; scores must be finite and >= 0")
        given[key] = value
    wanted = [f.frontier_id for f in request.frontiers[:max_frontiers]]
    missing = [fid for fid in wanted if fid not in given]
    if missing:
        raise MalformedReply(f"frontier_scores lacks frontier ids {missing}")
    # ids the request did not ask about are dropped (models sometimes invent them)
    scores = {fid: given[fid] for fid in wanted}
    total = sum(scores.values())
    if wanted and total <= 0:
        raise MalformedReply("frontier scores are all zero")
    return {fid: s / total for fid, s in scores.items()}


def parse_stage_reply(
    text: str, stage: str, request: ReasonRequest, templates: PromptTemplates | None = None, max_frontiers: int = 4
) -> dict[str, Any]:
    _check_stage(stage)
    obj = _extract_json(text)
    out: dict[str, Any] = {}
    for model in _STAGE_MODELS[stage]:
        if model is _Rank and not request.frontiers:
            out["frontier_scores"] = {}
            continue
        try:
            parsed = model.model_validate(obj)
        except ValidationError as exc:
            problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'reply'}: {e['msg']}" for e in exc.errors())
            raise MalformedReply(problems) from None
        values = parsed.model_dump()
        if model is _Rank:
            values["frontier_scores"] = _frontier_scores(parsed.frontier_scores, request, max_frontiers)
        out.update(values)
    return out


def _room_distribution(parts: dict[str, Any], templates: PromptTemplates) -> tuple[str, dict[str, float]]:
    room_type = str(parts.get("room_type", "unknown")).strip().lower() or "unknown"
    probs = {str(k).strip().lower(): float(v) for k, v in (parts.get("room_probabilities") or {}).items()}
    probs = {k: v for k, v in probs.items() if k}
    total = sum(probs.values())
    if total <= 0:
        probs = {room_type: 1.0}
        total = 1.0
    probs = {k: v / total for k, v in probs.items()}
    if room_type not in probs:
        room_type = max(probs, key=probs.__getitem__)
    return room_type, probs


def assemble_result(
    parts: dict[str, Any], request: ReasonRequest, backend: str, templates: PromptTemplates | None = None
) -> ReasonResult:
    t = templates or load_templates()
    room_type, probs = _room_distribution(parts, t)
    scores = parts.get("frontier_scores") or {}
    return ReasonResult(
        caption=str(parts.get("caption", "")),
        room_type=room_type,
        room_probabilities=probs,
        gate=float(min(1.0, max(0.0, parts.get("gate", 0.5)))),
        frontier_scores={int(k): float(v) for k, v in scores.items()},
        backend=backend,
    )


def parse_reply(
    text: str, request: ReasonRequest, backend: str = "vlm", templates: PromptTemplates | None = None
) -> ReasonResult:
    return assemble_result(parse_stage_reply(text, ALL_STAGE, request, templates), request, backend, templates)


def degraded_result(request: ReasonRequest, backend: str, reason: str, max_frontiers: int = 4) -> ReasonResult:
    ids = [f.frontier_id for f in request.frontiers[:max_frontiers]]
    return ReasonResult(
        caption="",
        room_type="unknown",
        room_probabilities={"unknown": 1.0},
        gate=0.5,
        frontier_scores={fid: 1.0 / len(ids) for fid in ids},
        backend=backend,
        degraded=True,
        reason=reason,
    )


def run_chain(
    request: ReasonRequest,
    complete: Callable[[list[dict[str, Any]]], str],
    *,
    mode: str = ALL_STAGE,
    backend: str = "vlm",
    image: str = "data_url",
    templates: PromptTemplates | None = None,
    max_frontiers: int = 4,
    retries: int = 1,
) -> ReasonResult:
    """Run the chain over ``complete`` (one model call: messages in, reply text out). ``mode`` is
    ``"all"`` (one call) or ``"chain"`` (the four stages in turn). Exceptions raised by ``complete``
    (transport failures: ``BackendUnavailable``) propagate; only malformed output degrades."""
    if mode not in (ALL_STAGE, "chain"):
        raise ValueError(f"mode must be 'all' or 'chain', got {mode!r}")
    t = templates or load_templates()
    stages = (ALL_STAGE,) if mode == ALL_STAGE else tuple(s for s in STAGES if s != "rank" or request.frontiers)
    parts: dict[str, Any] = {}
    for stage in stages:
        error: str | None = None
        for _attempt in range(retries + 1):
            messages = build_messages(request, stage, previous=parts, image=image, templates=t,
                                      max_frontiers=max_frontiers, error=error)
            reply = complete(messages)
            try:
                parts.update(parse_stage_reply(reply, stage, request, t, max_frontiers))
                error = None
                break
            except MalformedReply as exc:
                error = str(exc)
        if error is not None:
            return degraded_result(request, backend, f"malformed {stage} output after {retries + 1} tries: {error}",
                                   max_frontiers)
    return assemble_result(parts, request, backend, t)
