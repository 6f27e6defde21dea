"""What an oracle may know of the simulator: ``SubtaskTruth``, the narrow interface the evaluation runner hands
the oracle backends (``goalvlm.evaluation.oracles``) for the subtask being played. An oracle sees the world
through these few answers only -- never the world, its episodes or its renderer -- and nothing else in the
product holds one: only the runner, in process, has the simulator to build it from.

The room-object affinities come from the world generator's own table (``goalvlm.sim.categories``): what a
perfect semantic reasoner knows of these houses.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache

DESCRIPTION_ROOM = " in the "  # a generated description ends with the room it is in ("... in the kitchen")


@cache
def category_room_affinity(category: str) -> dict[str, float]:
    """Per room type, the probability that the generator furnishes such a room with at least one ``category``:
    its own draw, and for things that come with an anchor (a nightstand with a bed) the anchor's affinity
    times the companion's probability. Openings (windows, doors) and unknown names are in any room: 1 for
    every type, a ranking with no semantics in it."""
    from goalvlm.sim.categories import CATEGORIES, COMPANIONS, ROOM_TYPES

    cat = CATEGORIES.get(category)
    if cat is None or cat.placement == "opening":
        return dict.fromkeys(ROOM_TYPES, 1.0)
    absent = {room: 1.0 - cat.rooms.get(room, 0.0) for room in ROOM_TYPES}
    for anchor, companions in COMPANIONS.items():
        for name, _relation, probability, _count in companions:
            if name == category and anchor != category:
                with_anchor = category_room_affinity(anchor)
                for room in ROOM_TYPES:
                    absent[room] *= 1.0 - with_anchor[room] * probability
    return {room: 1.0 - a for room, a in absent.items()}


def goal_room_affinity(goal_text: str, category: str) -> dict[str, float]:
    """Per room type, how likely the goal is in such a room: a description names its room ("... in the
    kitchen"), which a perfect reader takes at its word; an object goal has its category's affinity."""
    from goalvlm.sim.categories import ROOM_TYPES

    named = goal_text.strip().rsplit(DESCRIPTION_ROOM, 1)
    if len(named) == 2 and named[1] in ROOM_TYPES:
        return {room: float(room == named[1]) for room in ROOM_TYPES}
    return dict(category_room_affinity(category))


@cache
def category_names() -> frozenset[str]:
    from goalvlm.sim.categories import CATEGORIES

    return frozenset(CATEGORIES)


class SubtaskTruth:
    """The simulator's answers for the subtask being played; ``begin`` moves it to the next subtask."""

    def __init__(self, scene, navigation, success_radius_m: float) -> None:
        self._scene, self._nav, self._radius = scene, navigation, float(success_radius_m)
        self._goal_text = ""
        self._targets: tuple[int, ...] = ()
        self._affinity: dict[str, float] = {}

    def begin(self, goal_text: str, category: str, targets: Sequence[int]) -> None:
        self._goal_text = goal_text.strip()
        self._targets = tuple(sorted(int(t) for t in targets))
        self._affinity = goal_room_affinity(goal_text, category)

    @property
    def goal_text(self) -> str:
        return self._goal_text

    @property
    def targets(self) -> tuple[int, ...]:
        """The instance ids any of which the subtask's goal names."""
        return self._targets

    @property
    def category_names(self) -> frozenset[str]:
        """Every object category the world generator knows."""
        return category_names()

    def room_type_at(self, x: float, y: float) -> str | None:
        room = self._scene.room_at(float(x), float(y))
        return room.room_type if room is not None else None

    def room_affinity(self, room_type: str | None) -> float:
        """How likely a room of ``room_type`` holds the goal (0 outside every room)."""
        return self._affinity.get(room_type, 0.0) if room_type is not None else 0.0

    def geodesic_to_target_m(self, x: float, y: float) -> float:
        """Shortest-path metres from ``(x, y)`` to the success region of the nearest target (inf: unreachable)."""
        field = self._nav.distance_field(self._targets, radius=self._radius)
        return self._nav.distance_at(field, float(x), float(y))
