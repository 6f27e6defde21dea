"""The goal of a subtask as a value object: parsed once from the goal text, it knows what to prompt the
detector with and which of the detections name the goal itself.

* a description goal ("the small grey rug next to the bed") is also prompted by its head noun ("rug"): a
  goal detection counts only where the head noun is detected on the same mask and the description scores
  nearly as high (``GoalConfig.description_*``) -- visibility scales both alike, so their ratio measures
  how well the attributes fit;
* a compound name ("glass door", or a description's head noun) is also prompted by its broader name
  ("door"), to check the goal only (``check_only``): a goal detection where the broader name scores the
  mask clearly higher is a plain one;
* a goal detection where another landmark's name scores the same mask clearly higher is that other object
  (``GoalConfig.reject_competitors``);
* the landmarks a description's relations name ("above the desk") are its ``anchors``, checked at the STOP
  (``GoalConfig.check_relations``);
* a description detected without its head noun is a hint of where to look closer only on a mask that one of
  the landmarks it names ("the coffee table" of "the mug on the coffee table") also scores: the description's
  room words and colours fit many things, and each false hint is a walk across the house.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from goalvlm.config import GoalConfig, GoalVLMConfig
from goalvlm.language import broader_name, head_noun, is_description, named_landmarks
from goalvlm.perception import Detection

HEAD_MISSED = "head noun not detected"


@dataclass(frozen=True)
class Goal:
    text: str  # as the detector is prompted with it
    head: str | None = None  # a description goal's head noun, prompted to verify it
    broader: str | None = None  # a compound name's broader name, prompted to verify it
    check_only: frozenset[str] = frozenset()  # prompted only to check the goal: never remembered or shown
    anchors: frozenset[str] = frozenset()  # the landmarks its relations name, checked at the STOP
    support: frozenset[str] = frozenset()  # the landmarks it names: a hint needs one of them on its mask

    @classmethod
    def parse(cls, goal_text: str, cfg: GoalVLMConfig, with_memory: bool) -> Goal:
        if not goal_text or not goal_text.strip():
            raise ValueError("goal text must be a non-empty string")
        verify = cfg.goal.verify_descriptions and is_description(goal_text)
        head = head_noun(goal_text) if verify else None
        broader = broader_name(head or goal_text) if cfg.goal.reject_broader_name else None
        vocabulary = cfg.policy.landmark_vocabulary
        named = set(named_landmarks(goal_text, vocabulary)) - {head, broader} if verify else set()
        anchors = named if cfg.goal.check_relations and with_memory else set()
        # the landmarks are prompted beside a goal detection only with a memory or competitor checks
        support = named if with_memory or cfg.goal.reject_competitors else set()
        return cls(text=goal_text.strip(), head=head, broader=broader,
                   check_only=frozenset({broader} - {None, *vocabulary}), anchors=frozenset(anchors),
                   support=frozenset(support))

    @property
    def noun(self) -> str:
        """What the goal is an instance of: the head noun of a description, else the goal itself."""
        return self.head or self.text

    def prompts(self) -> list[str]:
        """The goal's own prompts, the goal first."""
        return [self.text] + [p for p in (self.head, self.broader) if p is not None]

    def verify(self, detections: list[Detection], cfg: GoalConfig) -> Verdict:
        """Which of this frame's goal detections name the goal (see the module docstring)."""
        goal_dets = [d for d in detections if d.prompt == self.text]
        verdict = Verdict()
        if not goal_dets:
            return verdict
        heads = [d for d in detections if self.head is not None and d.prompt == self.head]
        rivals = [d for d in detections if cfg.reject_competitors and competes(d.prompt, self.noun)]
        broader = [d for d in detections if self.broader is not None and d.prompt == self.broader]
        support = [d for d in detections if d.prompt in self.support]
        for det in goal_dets:
            reference = det.score
            reason = None
            if self.head is not None:
                match, overlap = best_overlap(det, heads, cfg.mask_overlap)
                if match is None or overlap < cfg.description_mask_iou:
                    reason = HEAD_MISSED
                elif det.score < cfg.description_score_ratio * match.score:
                    reason = "attributes do not fit"
                else:
                    reference = match.score
            if reason is None and (rival := clearly_better(det, rivals, reference, cfg)) is not None:
                reason = f"looks more like {rival.prompt}"
            if reason is None and (plain := clearly_better(det, broader, reference, cfg)) is not None:
                reason = f"a plain {plain.prompt}"
            if reason is None:
                verdict.kept.append(det)
            else:
                if reason == HEAD_MISSED:
                    verdict.head_missed.append(det)
                    if not self.support or best_overlap(det, support, cfg.mask_overlap)[1] >= cfg.description_mask_iou:
                        verdict.hints.append(det)
                verdict.rejections.append(reason)
        return verdict


@dataclass
class Verdict:
    kept: list[Detection] = field(default_factory=list)  # detections of the goal itself
    head_missed: list[Detection] = field(default_factory=list)  # refused only for want of the head noun
    hints: list[Detection] = field(default_factory=list)  # those of them on a landmark the goal names
    rejections: list[str] = field(default_factory=list)  # why each refused one was refused


def competes(prompt: str, noun: str) -> bool:
    """Is ``prompt`` another object than ``noun`` -- not the same, a broader ("sink" for "bathroom sink") or a
    narrower ("kitchen sink" for "sink") name of it?"""
    a, b = set(prompt.lower().split()), set(noun.lower().split())
    return not (a <= b or b <= a)


def clearly_better(det: Detection, others: list[Detection], reference: float, cfg: GoalConfig) -> Detection | None:
    """The best-scoring of ``others`` on ``det``'s mask, if its score x ``competitor_ratio`` still beats
    ``reference`` (the goal's score on it); else None."""
    best = max((o for o in others if overlap(det, o, cfg.mask_overlap) >= cfg.description_mask_iou),
               key=lambda o: o.score, default=None)
    return best if best is not None and best.score * cfg.competitor_ratio > reference else None


def best_overlap(det: Detection, others: list[Detection], how: str = "iou") -> tuple[Detection | None, float]:
    """The detection overlapping ``det`` most (the higher score on ties) and that overlap (``overlap``)."""
    scored = [(overlap(det, o, how), o.score, i) for i, o in enumerate(others)]
    if not scored:
        return None, 0.0
    value, _, i = max(scored, key=lambda t: (t[0], t[1], -t[2]))
    return others[i], value


def best_label_per_mask(detections: list[Detection], min_overlap: float, how: str = "iou") -> list[Detection]:
    """One detection per object: where masks of several prompts overlap, the best-scoring prompt names it."""
    order = sorted(detections, key=lambda d: -d.score)
    kept: list[Detection] = []
    for det in order:
        if all(overlap(det, k, how) < min_overlap for k in kept):
            kept.append(det)
    return kept


def overlap(a: Detection, b: Detection, how: str = "iou") -> float:
    """Mask overlap of two detections (``GoalConfig.mask_overlap``: IoU, or the intersection over the smaller
    mask); 0 at once when their boxes (the masks' bounds) do not meet -- most pairs of a frame's detections,
    so a step with dozens of them stays cheap."""
    (ax0, ay0, ax1, ay1), (bx0, by0, bx1, by1) = a.box, b.box
    if ax1 <= bx0 or bx1 <= ax0 or ay1 <= by0 or by1 <= ay0:
        return 0.0
    return _mask_iou(a.mask, b.mask) if how == "iou" else _mask_overlap_of_smaller(a.mask, b.mask)


def _mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    if a.shape != b.shape:
        return 0.0
    union = np.count_nonzero(a | b)
    return np.count_nonzero(a & b) / union if union else 0.0


def _mask_overlap_of_smaller(a: np.ndarray, b: np.ndarray) -> float:
    if a.shape != b.shape:
        return 0.0
    smaller = min(np.count_nonzero(a), np.count_nonzero(b))
    return np.count_nonzero(a & b) / smaller if smaller else 0.0
