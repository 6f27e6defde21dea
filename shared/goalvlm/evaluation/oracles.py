"""Component oracles: one component of the policy replaced by the simulator's ground truth, to measure how much
a perfect version of that component would gain. They are upper bounds for ``goalvlm eval`` only, never a
default, and kept apart from the embedded backends (``goalvlm.backends``): they read the simulator through the
``SubtaskTruth`` the evaluation runner hands them, which nothing outside the runner has. A config cannot name
one (``goalvlm.config.refuse_oracle``), so no service ever serves one.

* ``--detector oracle`` -- ground-truth masks without noise: every instance in the frame (at least
  ``MIN_PIXELS`` pixels) whose name a prompt is -- its category, its description, or a broader name of its
  category that no category has ("sink" for a kitchen sink) -- with score 1 and exactly its pixels;
* ``--detector oracle-confirmation`` -- the configured detector, with every detection of the goal judged by
  ground truth: one whose mask lies mostly (``ON_TARGET_FRACTION``) on a target is the goal for sure (score 1
  for the goal, its head noun and its broader name alike, so every check passes), any other is dropped; the
  landmarks are the detector's own. What a perfect confirmation of what the detector sees would gain: no
  look-alike is ever taken for the goal, no true sighting refused;
* ``--reasoner oracle-semantic`` -- each frontier scored by how likely the true room holding its waypoint has
  the goal, by the world generator's room-object affinities (a description's named room for a description):
  what a perfect semantic reasoner would say;
* ``--reasoner oracle-geodesic`` -- each frontier scored by the true geodesic distance from its waypoint to
  the nearest target's success region, ``exp(-(d - d_min) / GEODESIC_SCALE_M)``: the best frontier choice
  any reasoner could make.

A reasoner oracle replaces the frontier ranking only: the caption, the room and the gate (the value map's
confidence) are the configured reasoner's, so a run measures the ranking alone.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, get_args

import numpy as np

from goalvlm.config import OracleDetector as OracleDetectorName
from goalvlm.config import OracleReasoner as OracleReasonerName
from goalvlm.evaluation.ground_truth import SubtaskTruth
from goalvlm.perception import (
    Detection,
    Detector,
    FrontierQuery,
    GroundTruth,
    InstanceInfo,
    Reasoner,
    ReasonRequest,
    ReasonResult,
)

MIN_PIXELS = 3  # as the sim detector: a smaller patch is no object a detector resolves
ON_TARGET_FRACTION = 0.5  # a goal detection is on a target when at least this share of its mask is
GEODESIC_SCALE_M = 1.0  # a frontier 1 m farther from the target scores e^-1 of the nearest one


def _name(text: str) -> str:
    return " ".join(text.lower().split())


class GroundTruthDetector:
    """``--detector oracle``: see the module docstring."""

    name = "oracle"

    def __init__(self, truth: SubtaskTruth, base: Callable[[], Detector] | None = None,
                 min_pixels: int = MIN_PIXELS) -> None:
        self._categories = truth.category_names
        self._min_pixels = int(min_pixels)
        self._names: dict[tuple[str, str], frozenset[str]] = {}

    def names_of(self, info: InstanceInfo) -> frozenset[str]:
        """The prompts that name ``info``'s instance."""
        key = (info.category, info.description)
        names = self._names.get(key)
        if names is None:
            words = _name(info.category).split()
            broader = {" ".join(words[i:]) for i in range(1, len(words))} - self._categories
            names = self._names[key] = frozenset({_name(info.category), *broader} | (
                {_name(info.description)} if info.description.strip() else set()))
        return names

    def detect(self, rgb: np.ndarray | None, prompts: list[str], threshold: float = 0.3,
               ground_truth: GroundTruth | None = None) -> list[Detection]:
        if ground_truth is None:
            raise ValueError("the oracle detector answers from the simulator's ground truth: pass ground_truth")
        ids = np.asarray(ground_truth.instance_ids)
        present, counts = np.unique(ids[ids > 0], return_counts=True)
        visible = [(int(i), ground_truth.instances[int(i)]) for i, n in zip(present, counts, strict=True)
                   if n >= self._min_pixels and int(i) in ground_truth.instances]
        masks: dict[int, np.ndarray] = {}
        detections = []
        for prompt in prompts:
            wanted = _name(prompt)
            for iid, info in visible:
                if wanted in self.names_of(info):
                    mask = masks.setdefault(iid, ids == iid)
                    detections.append(Detection(prompt=prompt, score=1.0, box=_box(mask), mask=mask, label=prompt))
        return detections


class ConfirmationOracle:
    """``--detector oracle-confirmation``: see the module docstring."""

    name = "oracle-confirmation"

    def __init__(self, truth: SubtaskTruth, base: Callable[[], Detector]) -> None:
        self.truth, self.base = truth, base()

    def goal_prompts(self) -> set[str]:
        """The prompts an agent asks to find the subtask's goal: the goal, a description's head noun, and the
        broader name it checks (``goalvlm.agent.goal.Goal``)."""
        from goalvlm.language import broader_name, head_noun, is_description

        goal = self.truth.goal_text
        head = head_noun(goal) if is_description(goal) else None
        return {_name(p) for p in (goal, head, broader_name(head or goal)) if p}

    def detect(self, rgb: np.ndarray | None, prompts: list[str], threshold: float = 0.3,
               ground_truth: GroundTruth | None = None) -> list[Detection]:
        if ground_truth is None:
            raise ValueError("the confirmation oracle judges from the simulator's ground truth: pass ground_truth")
        detections = self.base.detect(rgb, prompts, threshold, ground_truth)
        ids = np.asarray(ground_truth.instance_ids)
        on_target = np.isin(ids, np.asarray(self.truth.targets, dtype=ids.dtype))
        wanted = self.goal_prompts()
        asked = [p for p in prompts if _name(p) in wanted]
        kept = [d for d in detections if _name(d.prompt) not in wanted]
        masks: list[np.ndarray] = []
        for d in detections:
            if _name(d.prompt) in wanted and d.mask.any() and on_target[d.mask].mean() >= ON_TARGET_FRACTION:
                mask = d.mask & on_target
                if not any(np.array_equal(mask, m) for m in masks):
                    masks.append(mask)
        for mask in masks:  # every goal prompt on every sighted target: the goal, beyond doubt
            kept += [Detection(prompt=p, score=1.0, box=_box(mask), mask=mask, label=p) for p in asked]
        return kept


def _box(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)


class _RankingOracle:
    """A reasoner whose frontier ranking is ground truth and whose other answers are ``base``'s."""

    name = ""

    def __init__(self, truth: SubtaskTruth, base: Reasoner) -> None:
        self.truth, self.base = truth, base

    def frontier_weights(self, points: list[tuple[float, float]]) -> np.ndarray:
        raise NotImplementedError

    def reason(self, request: ReasonRequest) -> ReasonResult:
        if request.goal.strip() != self.truth.goal_text:
            raise ValueError(f"the {self.name} oracle knows the subtask's goal {self.truth.goal_text!r}, "
                             f"not {request.goal!r}")
        answer = self.base.reason(dataclasses.replace(request, frontiers=[]))
        if not request.frontiers:
            return dataclasses.replace(answer, backend=self.name)
        weights = self.frontier_weights([_waypoint(f) for f in request.frontiers])
        scores = as_distribution(weights)
        return dataclasses.replace(answer, backend=self.name, frontier_scores={
            f.frontier_id: float(p) for f, p in zip(request.frontiers, scores, strict=True)})


def _waypoint(frontier: FrontierQuery) -> tuple[float, float]:
    if frontier.world_xy is None:
        raise ValueError(f"frontier {frontier.frontier_id} has no world_xy: an oracle ranks in process only")
    return frontier.world_xy


def as_distribution(weights: np.ndarray) -> np.ndarray:
    """Non-negative weights as probabilities; uniform where none is positive (nothing tells them apart)."""
    w = np.where(np.isfinite(weights) & (weights > 0), weights, 0.0)
    total = float(w.sum())
    return w / total if total > 0 else np.full(len(w), 1.0 / max(len(w), 1))


class SemanticOracle(_RankingOracle):
    """``--reasoner oracle-semantic``: see the module docstring."""

    name = "oracle-semantic"

    def frontier_weights(self, points: list[tuple[float, float]]) -> np.ndarray:
        t = self.truth
        return np.array([t.room_affinity(t.room_type_at(x, y)) for x, y in points], dtype=np.float64)


class GeodesicOracle(_RankingOracle):
    """``--reasoner oracle-geodesic``: see the module docstring."""

    name = "oracle-geodesic"

    def frontier_weights(self, points: list[tuple[float, float]]) -> np.ndarray:
        d = np.array([self.truth.geodesic_to_target_m(x, y) for x, y in points], dtype=np.float64)
        finite = d[np.isfinite(d)]
        if finite.size == 0:
            return np.zeros(len(d))
        return np.where(np.isfinite(d), np.exp(-(d - finite.min()) / GEODESIC_SCALE_M), 0.0)


# a detector oracle is made from the subtask's truth and, to wrap it, a maker of the configured detector
ORACLE_DETECTORS: dict[str, Callable[[SubtaskTruth, Callable[[], Detector]], Detector]] = {
    "oracle": GroundTruthDetector,
    "oracle-confirmation": ConfirmationOracle,
}
ORACLE_REASONERS: dict[str, Callable[[SubtaskTruth, Reasoner], Reasoner]] = {
    "oracle-semantic": SemanticOracle,
    "oracle-geodesic": GeodesicOracle,
}
if set(ORACLE_DETECTORS) != set(get_args(OracleDetectorName)) or \
        set(ORACLE_REASONERS) != set(get_args(OracleReasonerName)):
    raise RuntimeError("the oracle registry and goalvlm.config's oracle names differ")


@dataclass(frozen=True)
class Oracles:
    """Which components of a run are oracles (``None``: the configured backend)."""

    detector: str | None = None
    reasoner: str | None = None

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> Oracles:
        detector, reasoner = options.get("detector"), options.get("reasoner")
        return cls(detector if detector in ORACLE_DETECTORS else None,
                   reasoner if reasoner in ORACLE_REASONERS else None)

    def __bool__(self) -> bool:
        return bool(self.detector or self.reasoner)

    def detector_for(self, truth: SubtaskTruth, base: Callable[[], Detector]) -> Detector | None:
        return ORACLE_DETECTORS[self.detector](truth, base) if self.detector else None

    def reasoner_for(self, truth: SubtaskTruth, base: Reasoner) -> Reasoner:
        return ORACLE_REASONERS[self.reasoner](truth, base) if self.reasoner else base


def is_oracle(name: str | None) -> bool:
    return name in ORACLE_DETECTORS or name in ORACLE_REASONERS


__all__ = ["GEODESIC_SCALE_M", "MIN_PIXELS", "ON_TARGET_FRACTION", "ORACLE_DETECTORS", "ORACLE_REASONERS",
           "ConfirmationOracle", "GeodesicOracle", "GroundTruthDetector", "Oracles", "SemanticOracle",
           "as_distribution", "is_oracle"]
