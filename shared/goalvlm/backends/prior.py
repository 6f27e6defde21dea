"""The embedded reasoner: zero-shot commonsense from the MiniLM sentence encoder, no image model.

It answers the same four questions as the VLM prompt chain, from text alone:

* **room type** of the current view: every room type has a phrasing in the prompt templates ("a kitchen,
  where food is cooked and stored"); the room belief of a set of object labels is
  ``softmax_j(mean_l cos(l, room_j) / room_temperature)`` (uniform for an empty set);
* **goal-room affinity** ``a_j = cos(goal, room_j)``: where the target is typically found;
* **gate**: ``max(room_match, label_match)``, where ``room_match`` is the expected affinity of the current
  room belief rescaled so the least and most goal-like rooms map to 0 and 1, and ``label_match`` rises
  from 0 to 1 as the best cosine between the goal and a visible label goes from 0.5 to 0.9;
* **frontier ranking**: each frontier gets ``z = relevance(room belief of its landmarks) + max_l cos(goal, l)
  - distance_weight * distance``, where ``relevance(b) = sum_j b_j a_j``. A frontier with no mapped
  landmarks (unexplored) gets the neutral value: the room relevance of a uniform belief and
  ``NEUTRAL_OBJECT_SIMILARITY``, the cosine MiniLM typically gives two unrelated household objects.
  Probabilities are ``softmax(z / frontier_temperature)``.

All knowledge comes from the sentence encoder and the room phrasings; there is no object -> room table
(in particular nothing from the world generator). Deterministic: same request, same answer.
"""

from __future__ import annotations

import numpy as np

from goalvlm.backends.prompt_chain import PromptTemplates, load_templates
from goalvlm.perception import ReasonRequest, ReasonResult

NEUTRAL_OBJECT_SIMILARITY = 0.30  # MiniLM cosine of unrelated household object names is ~0.25-0.35
ROOM_TEMPERATURE = 0.05  # cosine gaps between rooms are ~0.1-0.3: this makes a 0.1 gap a factor e^2
FRONTIER_TEMPERATURE = 0.10  # a 0.3 gap in z (a kitchen landmark vs a bedroom one for a fridge) ~ 20x
DISTANCE_WEIGHT = 0.01  # per metre: a tie-break between equally relevant frontiers, not a planner


def _softmax(z: np.ndarray, temperature: float) -> np.ndarray:
    s = (z - z.max()) / temperature
    e = np.exp(s)
    return e / e.sum()


class PriorReasoner:
    name = "prior"

    def __init__(
        self,
        templates: PromptTemplates | None = None,
        room_temperature: float = ROOM_TEMPERATURE,
        frontier_temperature: float = FRONTIER_TEMPERATURE,
        distance_weight: float = DISTANCE_WEIGHT,
        encoder=None,
    ) -> None:
        if room_temperature <= 0 or frontier_temperature <= 0:
            raise ValueError("temperatures must be positive")
        t = templates or load_templates()
        self.room_names = list(t.room_types)
        self._room_phrases = list(t.room_types.values())
        self.room_temperature = room_temperature
        self.frontier_temperature = frontier_temperature
        self.distance_weight = distance_weight
        if encoder is None:
            from goalvlm.text import get_text_encoder

            encoder = get_text_encoder()
        self._encoder = encoder
        self._room_vecs = encoder.encode(self._room_phrases)  # (R, D), unit norm

    def warmup(self) -> None:
        self.reason(ReasonRequest(goal="chair", frontiers=[]))

    def _room_belief(self, labels: list[str]) -> np.ndarray:
        if not labels:
            return np.full(len(self.room_names), 1.0 / len(self.room_names))
        sims = self._encoder.encode(labels) @ self._room_vecs.T  # (L, R)
        return _softmax(sims.mean(axis=0), self.room_temperature)

    def reason(self, request: ReasonRequest) -> ReasonResult:
        goal = request.goal.strip()
        if not goal:
            raise ValueError("the goal text is empty")
        ids = [f.frontier_id for f in request.frontiers]
        if len(set(ids)) != len(ids):
            raise ValueError(f"frontier ids must be unique, got {ids}")
        goal_vec = self._encoder.encode(goal)
        affinity = self._room_vecs @ goal_vec  # a_j

        labels = [v.strip() for v in request.visible_labels if v.strip()]
        here = self._room_belief(labels)
        # with nothing in view the belief is uniform: say so rather than name the first room
        room_type = self.room_names[int(np.argmax(here))] if labels else "unknown"
        spread = float(affinity.max() - affinity.min())
        room_match = float((here @ affinity - affinity.min()) / spread) if spread > 1e-9 else 0.5
        label_match = 0.0
        if labels:
            best = float((self._encoder.encode(labels) @ goal_vec).max())
            label_match = float(np.clip((best - 0.5) / 0.4, 0.0, 1.0))
        gate = float(np.clip(max(room_match, label_match), 0.0, 1.0))

        scores: dict[int, float] = {}
        if request.frontiers:
            z = np.empty(len(request.frontiers))
            for i, f in enumerate(request.frontiers):
                landmarks = [m.strip() for m in f.landmarks if m.strip()]
                relevance = float(self._room_belief(landmarks) @ affinity)
                if landmarks:
                    direct = float((self._encoder.encode(landmarks) @ goal_vec).max())
                else:
                    direct = NEUTRAL_OBJECT_SIMILARITY
                z[i] = relevance + direct - self.distance_weight * max(0.0, float(f.distance_m))
            probs = _softmax(z, self.frontier_temperature)
            scores = {f.frontier_id: float(p) for f, p in zip(request.frontiers, probs, strict=True)}

        seen = ", ".join(labels) if labels else "nothing recognised"
        room_words = f"most likely a {room_type} ({here.max():.0%})" if labels else "room type unknown"
        caption = f"In view: {seen}; {room_words}; looking for {goal}."
        return ReasonResult(
            caption=caption,
            room_type=room_type,
            room_probabilities={name: float(p) for name, p in zip(self.room_names, here, strict=True)},
            gate=gate,
            frontier_scores=scores,
            backend=self.name,
        )
