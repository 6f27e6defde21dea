"""Object memory across the subtasks of an episode (beyond the paper).

A GOAT episode asks for several targets in the same house; the paper re-explores for each. The team keeps
here every confident detection of any prompted label (the landmark vocabulary and past targets) with its
map position, so that a later subtask whose goal matches a remembered label ("fridge" after the landmark
"refrigerator" was seen) can approach it directly. An entry whose approach fails to confirm the goal is
marked rejected: it is never offered again, and later sightings of the same label at the same place merge
into it instead of resurrecting it, so a persistent false positive is not retried forever.

Positions are world ``(x, y)`` metres (``goalvlm.geometry``). The encoder is anything with
``encode(list[str]) -> (n, d)`` unit-norm embeddings, normally ``goalvlm.text.get_text_encoder()``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from goalvlm.appearance import colour_distance, goal_colour


class _Encoder(Protocol):
    def encode(self, texts: list[str] | str) -> np.ndarray: ...


@dataclass
class MemoryEntry:
    entry_id: int
    label: str  # the prompt that detected it
    x: float
    y: float
    score: float  # best detection score seen
    count: int = 1  # sightings merged into this entry
    rejected: bool = False
    first_step: int | None = None
    last_step: int | None = None
    # mean RGB its masks showed (``goalvlm.appearance.mask_colour``) over the sightings that had an image
    colour: tuple[float, float, float] | None = None
    colour_count: int = 0
    seen_by: tuple[int, ...] = ()  # the agents whose sightings went into it (set by the team memory's fold)
    embedding: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32), repr=False, compare=False)

    @property
    def xy(self) -> tuple[float, float]:
        return (self.x, self.y)

    def to_dict(self) -> dict[str, Any]:
        return {
            "entry_id": self.entry_id, "label": self.label, "x": self.x, "y": self.y, "score": self.score,
            "count": self.count, "rejected": self.rejected, "first_step": self.first_step,
            "last_step": self.last_step, "colour": None if self.colour is None else list(self.colour),
            "colour_count": self.colour_count, "seen_by": list(self.seen_by),
        }


@dataclass(frozen=True)
class MemoryOp:
    """One change an agent made to its replica of the team memory, replayed on the team memory itself:
    a sighting (``add``), or a verdict on an entry (``reject``, ``clear``)."""

    kind: Literal["add", "reject", "clear"]
    label: str = ""
    x: float = 0.0
    y: float = 0.0
    score: float = 0.0
    step: int | None = None
    colour: tuple[float, float, float] | None = None
    entry_id: int | None = None


def _normalise_label(label: str) -> str:
    return " ".join(label.strip().lower().split())


class ObjectMemory:
    """Remembered detections of one team. Not thread-safe: one owner, share by ``merge``."""

    def __init__(
        self,
        encoder: _Encoder,
        match_threshold: float = 0.8,
        merge_radius_m: float = 1.0,
        min_score: float = 0.3,
        relation_radius_m: float = 2.0,
    ) -> None:
        if not -1.0 <= match_threshold <= 1.0:
            raise ValueError(f"match_threshold is a cosine similarity in [-1, 1], got {match_threshold}")
        if not merge_radius_m > 0:
            raise ValueError(f"merge_radius_m must be positive, got {merge_radius_m}")
        self.encoder = encoder
        self.match_threshold = float(match_threshold)
        self.merge_radius_m = float(merge_radius_m)
        self.min_score = float(min_score)
        if not relation_radius_m > 0:
            raise ValueError(f"relation_radius_m must be positive, got {relation_radius_m}")
        self.relation_radius_m = float(relation_radius_m)
        self._entries: dict[int, MemoryEntry] = {}
        self._next_id = 0
        self._embeddings: dict[str, np.ndarray] = {}
        # a replica records what its owner changed, for the team memory (``take_ops``, ``refresh_from``)
        self.records_ops = False
        self._ops: list[MemoryOp] = []
        self._touched: set[int] = set()

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def entries(self) -> list[MemoryEntry]:
        return list(self._entries.values())

    @property
    def next_id(self) -> int:
        """The id the next new entry gets."""
        return self._next_id

    def by_id(self) -> dict[int, MemoryEntry]:
        """Every entry by its id (read-only use: the team rules look leads up here)."""
        return self._entries

    def _embed(self, label: str) -> np.ndarray:
        cached = self._embeddings.get(label)
        if cached is None:
            cached = self._embeddings[label] = np.asarray(self.encoder.encode([label]), dtype=np.float32)[0]
        return cached

    def _nearest_same_label(self, label: str, x: float, y: float) -> MemoryEntry | None:
        best, best_d = None, self.merge_radius_m
        for e in self._entries.values():
            if e.label != label:
                continue
            d = math.hypot(e.x - x, e.y - y)
            if d <= best_d:
                best, best_d = e, d
        return best

    def add(
        self, label: str, x: float, y: float, score: float, step: int | None = None, count: int = 1,
        rejected: bool = False, colour: np.ndarray | tuple[float, float, float] | None = None,
    ) -> MemoryEntry | None:
        """Store one sighting (or ``count`` merged ones). Returns the entry it went into, or ``None`` when
        the score is below ``min_score``. Same-label entries within ``merge_radius_m`` merge: count-weighted
        mean position and colour, max score, summed count; a rejected entry stays rejected. ``colour`` is
        the RGB the sighting's mask showed (None: no image)."""
        label = _normalise_label(label)
        if not label:
            raise ValueError("a memory label must be a non-empty string")
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"position must be finite, got ({x}, {y})")
        if not (math.isfinite(score) and 0.0 <= score <= 1.0):
            raise ValueError(f"score must be in [0, 1], got {score}")
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        rgb = None
        if colour is not None:
            rgb = tuple(float(c) for c in np.asarray(colour, dtype=np.float64).reshape(-1))
            if len(rgb) != 3 or not all(math.isfinite(c) and 0.0 <= c <= 255.0 for c in rgb):
                raise ValueError(f"colour must be an RGB triple in [0, 255], got {colour}")
        if score < self.min_score:
            return None
        entry = self._insert(label, float(x), float(y), float(score), step, count, rejected, rgb, count)
        if self.records_ops:
            self._ops.append(MemoryOp("add", label, float(x), float(y), float(score), step, rgb))
            self._touched.add(entry.entry_id)
        return entry

    def _insert(
        self, label: str, x: float, y: float, score: float, step: int | None, count: int, rejected: bool,
        colour: tuple[float, float, float] | None = None, colour_count: int = 0,
    ) -> MemoryEntry:
        if colour is None or colour_count <= 0:
            colour, colour_count = None, 0
        entry = self._nearest_same_label(label, x, y)
        if entry is None:
            entry = MemoryEntry(
                entry_id=self._next_id, label=label, x=x, y=y, score=score, count=count,
                rejected=rejected, first_step=step, last_step=step, embedding=self._embed(label),
                colour=colour, colour_count=colour_count,
            )
            self._entries[entry.entry_id] = entry
            self._next_id += 1
            return entry
        if colour is not None:
            seen, old = entry.colour_count, entry.colour or (0.0, 0.0, 0.0)
            entry.colour = tuple((o * seen + c * colour_count) / (seen + colour_count)
                                 for o, c in zip(old, colour, strict=True))
            entry.colour_count = seen + colour_count
        total = entry.count + count
        entry.x = (entry.x * entry.count + x * count) / total
        entry.y = (entry.y * entry.count + y * count) / total
        entry.count = total
        entry.score = max(entry.score, score)
        entry.rejected = entry.rejected or rejected
        if step is not None:
            entry.first_step = step if entry.first_step is None else min(entry.first_step, step)
            entry.last_step = step if entry.last_step is None else max(entry.last_step, step)
        return entry

    def similarities(self, goal_text: str) -> dict[int, float]:
        """Cosine similarity of ``goal_text`` to every entry's label, by entry id."""
        if not self._entries:
            return {}
        goal = self._embed(_normalise_label(goal_text))
        ids = list(self._entries)
        sims = np.stack([self._entries[i].embedding for i in ids]) @ goal
        return {i: float(s) for i, s in zip(ids, sims, strict=True)}

    def query(self, goal_text: str) -> list[MemoryEntry]:
        """Non-rejected entries whose label matches ``goal_text`` (similarity >= ``match_threshold``), best
        first by similarity * score."""
        return [e for _, e in self.ranked(goal_text)]

    def ranked(self, goal_text: str) -> list[tuple[float, MemoryEntry]]:
        """``query`` with each entry's rank value (similarity * score)."""
        if not _normalise_label(goal_text):
            raise ValueError("goal text must be a non-empty string")
        sims = self.similarities(goal_text)
        hits = [(float(sims[i] * e.score), e) for i, e in self._entries.items()
                if not e.rejected and sims[i] >= self.match_threshold]
        hits.sort(key=lambda item: (-item[0], item[1].entry_id))
        return hits

    def query_head_noun(self, goal_text: str) -> list[MemoryEntry]:
        """Entries whose label is the object a language description names: among the labels written out in
        the description, the one mentioned first ("the silver refrigerator next to the washing machine" ->
        refrigerator, not washing machine). Best first by how many of the other labels the description names
        have an entry within ``relation_radius_m`` ("the gold ceiling light next to the bed": the ceiling light
        with a bed beside it, of the eight seen), then by score. Approach then confirms or rejects them."""
        return [e for _, e in self.head_noun_ranked(goal_text)]

    def head_noun_ranked(self, goal_text: str, colour_weight: float = 0.0) -> list[tuple[int, MemoryEntry]]:
        """``query_head_noun`` with each entry's support (how many of the other named labels are near it).
        ``colour_weight`` > 0: among entries of equal support, rank by the score less ``colour_weight`` times
        the distance of the entry's remembered colour from the colour the description names
        (``goalvlm.appearance``; no penalty for an entry never seen in colour)."""
        text = f" {_normalise_label(goal_text)} "
        positions = {}
        for e in self._entries.values():
            if e.rejected:
                continue
            at = text.find(f" {e.label} ")
            if at >= 0:
                positions.setdefault(e.label, at)
        if not positions:
            return []
        head = min(positions, key=lambda label: (positions[label], -len(label)))
        hits = [e for e in self._entries.values() if not e.rejected and e.label == head]
        landmarks = [e for e in self._entries.values() if not e.rejected and e.label in positions and e.label != head]

        def support(entry: MemoryEntry) -> int:
            return len({m.label for m in landmarks
                        if math.hypot(m.x - entry.x, m.y - entry.y) <= self.relation_radius_m})

        if not colour_weight >= 0:
            raise ValueError(f"colour_weight must be >= 0, got {colour_weight}")
        named = goal_colour(goal_text) if colour_weight > 0 else None

        def ranking_score(entry: MemoryEntry) -> float:
            if named is None or entry.colour is None:
                return entry.score
            return entry.score - colour_weight * colour_distance(np.asarray(entry.colour), named)

        ranked = [(support(e), e) for e in hits]
        ranked.sort(key=lambda item: (-item[0], -ranking_score(item[1]), item[1].entry_id))
        return ranked

    def mark_rejected(self, entry: MemoryEntry | int) -> None:
        """The approach to this entry did not confirm the goal: never offer it again."""
        self._set_rejected(self._entry(entry), True)

    def clear_rejection(self, entry: MemoryEntry | int) -> None:
        """Offer an entry again: it was rejected for one goal only (not the instance a description named)."""
        self._set_rejected(self._entry(entry), False)

    def _set_rejected(self, entry: MemoryEntry, rejected: bool) -> None:
        entry.rejected = rejected
        if self.records_ops:
            self._ops.append(MemoryOp("reject" if rejected else "clear", entry_id=entry.entry_id))
            self._touched.add(entry.entry_id)

    # ------------------------------------------------------------------ the team memory and its replicas
    def apply(self, op: MemoryOp) -> set[int]:
        """Replay a teammate's change; returns the entry ids it touched. A verdict on an entry this memory
        does not hold (a teammate's stale id) is ignored: verdicts never create entries."""
        if op.kind == "add":
            entry = self.add(op.label, op.x, op.y, op.score, step=op.step, colour=op.colour)
            return set() if entry is None else {entry.entry_id}
        entry = self._entries.get(int(op.entry_id)) if op.entry_id is not None else None
        if entry is None:
            return set()
        self._set_rejected(entry, op.kind == "reject")
        return {entry.entry_id}

    def replica(self) -> ObjectMemory:
        """A copy of this memory for one agent, recording what the agent changes in it."""
        copy = ObjectMemory(self.encoder, self.match_threshold, self.merge_radius_m, self.min_score,
                            self.relation_radius_m)
        copy._embeddings = self._embeddings
        copy.refresh_from(self)
        copy.records_ops = True
        return copy

    def adopt_entries(self, entries: list[MemoryEntry], next_id: int) -> None:
        """Hold exactly ``entries`` from now on (the team memory as the fusion broker shares it); entry objects
        of ids kept are updated in place."""
        team = ObjectMemory(self.encoder, self.match_threshold, self.merge_radius_m, self.min_score,
                            self.relation_radius_m)
        team._embeddings = self._embeddings
        for e in sorted(entries, key=lambda e: e.entry_id):
            e.label = _normalise_label(e.label)
            e.embedding = team._embed(e.label)
            team._entries[e.entry_id] = e
        team._next_id = max([int(next_id), *(i + 1 for i in team._entries)])
        self.refresh_from(team)

    def rebase(self, entries: list[MemoryEntry], next_id: int, pending: list[MemoryOp]) -> None:
        """Hold the team memory ``entries`` with this replica's ``pending`` changes (sent, not yet folded into
        it) replayed on top; the replay is not recorded again."""
        self.adopt_entries(entries, next_id)
        recording, self.records_ops = self.records_ops, False
        for op in pending:
            self.apply(op)
        self.records_ops = recording

    def note_sighting(self, entry_id: int, agent_id: int) -> None:
        """Record that ``agent_id``'s sighting went into entry ``entry_id`` (diagnostics: who saw what)."""
        entry = self._entries.get(entry_id)
        if entry is not None and agent_id not in entry.seen_by:
            entry.seen_by = tuple(sorted((*entry.seen_by, agent_id)))

    def take_ops(self) -> list[MemoryOp]:
        """The changes recorded since the last call (a replica's share of the team memory's next fold)."""
        ops, self._ops = self._ops, []
        return ops

    def refresh_from(self, team: ObjectMemory, touched: set[int] | None = None) -> None:
        """Make this replica equal to the team memory again: the entries ``touched`` by the last fold, and
        those this replica changed itself since the last refresh (``None``: every entry). Entry objects are
        updated in place, so an agent's reference to its lead stays valid."""
        ids = set(team._entries) | set(self._entries) if touched is None else touched | self._touched
        for entry_id in ids:
            source = team._entries.get(entry_id)
            if source is None:
                self._entries.pop(entry_id, None)
                continue
            mine = self._entries.get(entry_id)
            if mine is None:
                self._entries[entry_id] = dataclasses.replace(source)
            else:
                for f in dataclasses.fields(source):
                    setattr(mine, f.name, getattr(source, f.name))
        if touched is not None and len(self._entries) != len(team._entries):
            self.refresh_from(team, None)  # a provisional entry the fold did not keep: compare every id
            return
        self._entries = dict(sorted(self._entries.items()))
        self._next_id = team._next_id
        self._touched = set()

    def _entry(self, entry: MemoryEntry | int) -> MemoryEntry:
        entry_id = entry.entry_id if isinstance(entry, MemoryEntry) else int(entry)
        if entry_id not in self._entries:
            raise KeyError(f"no memory entry {entry_id}")
        return self._entries[entry_id]

    def labels_near(self, x: float, y: float, radius_m: float) -> list[str]:
        """Distinct labels of non-rejected entries within ``radius_m`` (e.g. landmarks near a frontier)."""
        found = {e.label for e in self._entries.values()
                 if not e.rejected and math.hypot(e.x - x, e.y - y) <= radius_m}
        return sorted(found)

    def merge(self, other: ObjectMemory) -> None:
        """Fold another memory (a teammate's) into this one, entry by entry, with the same merge rule as
        ``add``; rejections carry over. Sightings are summed, so merge each sighting once: share deltas or
        one team memory, not the same memory again and again."""
        if other is self:
            return
        for e in sorted(other._entries.values(), key=lambda e: e.entry_id):
            # the teammate already judged these confident: its own min_score applied
            kept = self._insert(e.label, e.x, e.y, e.score, e.first_step, e.count, e.rejected, e.colour,
                                e.colour_count)
            if e.last_step is not None:
                kept.last_step = e.last_step if kept.last_step is None else max(kept.last_step, e.last_step)

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": 1, "match_threshold": self.match_threshold, "merge_radius_m": self.merge_radius_m,
            "min_score": self.min_score, "next_id": self._next_id,
            "entries": [e.to_dict() for e in self._entries.values()],
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], encoder: _Encoder) -> ObjectMemory:
        """Rebuild a memory; label embeddings are recomputed with ``encoder`` rather than serialised."""
        if data.get("version") != 1:
            raise ValueError(f"unsupported object memory version {data.get('version')!r}")
        memory = cls(encoder, match_threshold=data["match_threshold"], merge_radius_m=data["merge_radius_m"],
                     min_score=data["min_score"])
        for raw in data["entries"]:
            entry = MemoryEntry(**raw)
            entry.seen_by = tuple(entry.seen_by)
            if entry.colour is not None:
                entry.colour = tuple(float(c) for c in entry.colour)
            entry.label = _normalise_label(entry.label)
            entry.embedding = memory._embed(entry.label)
            if entry.entry_id in memory._entries:
                raise ValueError(f"duplicate memory entry id {entry.entry_id}")
            memory._entries[entry.entry_id] = entry
        memory._next_id = max([int(data["next_id"]), *(i + 1 for i in memory._entries)])
        return memory
