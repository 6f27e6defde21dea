"""GOAT-style multi-target episodes on generated houses, reproducible from ``(split, index, seed)``.

Splits use disjoint house-seed ranges; episode ``i`` of a split is played in the house of seed
``SPLIT_SCENE_SEEDS[split][0] + i``:

========  ===================  ==========
split     house seeds          episodes
========  ===================  ==========
train     0 - 9 999            10 000
val       10 000 - 10 999      1 000
test      11 000 - 11 999      1 000
========  ===================  ==========

That is the ``"default"`` world. ``WORLDS`` holds the others: the ``"large"`` world's houses are the
generator's large layout (12-20 rooms on branching hallways) from seeds 100 000 - 109 999 (train),
110 000 - 110 999 (val) and 111 000 - 111 999 (test), its chains 5-10 subtasks long, each target drawn
3-5 doorways from the previous one (``sample_tasks``' ``target_hops``).

An episode is a chain of 5-7 subtasks (default world), each ended by the agent's STOP, in one house, with
start poses for ``N`` agents a metre or so from each other. A subtask is either

* ``"object"``: a category ("refrigerator"); **any** instance of it counts, ``instance_ids`` lists all of
  them that are reachable from the start;
* ``"description"``: one instance named by its language description ("the red armchair next to the
  window in the living room"); ``instance_ids`` is that one instance.

Every target is reachable (its success region -- navigable cells within ``success_radius_m`` of its
surface -- lies in the start poses' connected component), and the chain is spread through the house:
consecutive targets prefer different rooms and a category appears once per episode where the house
allows. Doors and windows are structure, not targets.

JSON schema (``Episode.to_json``; close to GOAT-Bench's, with poses in the world frame of
:mod:`goalvlm.geometry`)::

    {
      "format": "goalvlm.episode", "version": 1,
      "episode_id": "val_00012",
      "split": "val", "index": 12, "seed": 0,                   # seed: the episode-sampling seed
      "scene": {"generator": "goalvlm.sim.house", "seed": 10012, "content_hash": "<sha256>"},
                # a world's house options too: "options": {"layout": "large"}
                # or {"path": "<Scene.save folder>"} or {"glb": "<file.glb>", "metadata": "<side.json>"}
      "num_agents": 2,
      "start_poses": [{"agent_id": 0, "position": [x, y, 0.0], "heading_rad": theta}, ...],
      "tasks": [{"kind": "object", "category": "refrigerator", "instance_ids": [12, 31],
                 "description": "", "room_types": ["kitchen"]},
                {"kind": "description", "category": "armchair", "instance_ids": [7],
                 "description": "the red armchair next to the window in the living room",
                 "room_types": ["living room"]}, ...],
      "success_radius_m": 1.0, "step_budget": 500,
      "info": {"start_geodesic_m": [...]}                        # from agent 0's start to each target
    }

``content_hash`` (when present) is checked when the scene is loaded, so an episode file cannot silently
be played in a different house.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from goalvlm.sim.navigation import NavigationGrid
from goalvlm.sim.world import add_teammates, place_agents

FORMAT = "goalvlm.episode"
VERSION = 1
SPLIT_SCENE_SEEDS: dict[str, tuple[int, int]] = {"train": (0, 10_000), "val": (10_000, 11_000),
                                                 "test": (11_000, 12_000)}
SPLIT_CODES = {"train": 1, "val": 2, "test": 3}
KINDS = ("object", "description")
MIN_TASKS, MAX_TASKS = 5, 7
EPISODE_TEAM_SIZE = 2  # the team the tasks and starts are drawn for; other sizes share its episode
TEAMMATE_STREAM = 1  # the random stream of the teammates a team larger than EPISODE_TEAM_SIZE adds
NON_TARGET_CATEGORIES = frozenset({"door", "window"})
HOUSE_GENERATOR = "goalvlm.sim.house"
NEAR_M = 2.0  # consecutive targets closer than this are drawn 10x less often
OFF_HOPS_WEIGHT = 0.02  # a world with preferred target hops draws a target outside them this much less often


@dataclass(frozen=True)
class WorldSetting:
    """A family of houses and episodes: the house generator's options, the house seeds of each split, the
    chain length and, optionally, how many rooms (doors on the shortest room-to-room path) consecutive
    targets are preferably apart."""

    name: str
    house: dict[str, Any]
    scene_seeds: dict[str, tuple[int, int]]
    tasks: tuple[int, int] = (MIN_TASKS, MAX_TASKS)
    target_hops: tuple[int, int] | None = None

    def make_house(self, seed: int):
        from goalvlm.sim.house import generate_house

        return generate_house(seed, **self.house)


WORLDS: dict[str, WorldSetting] = {
    "default": WorldSetting("default", {}, SPLIT_SCENE_SEEDS),
    "large": WorldSetting("large", {"layout": "large"},
                          {"train": (100_000, 110_000), "val": (110_000, 111_000), "test": (111_000, 112_000)},
                          tasks=(5, 10), target_hops=(3, 5)),
}


def world_setting(name: str) -> WorldSetting:
    if name not in WORLDS:
        raise ValueError(f"world must be one of {sorted(WORLDS)}, got {name!r}")
    return WORLDS[name]


@dataclass
class Task:
    kind: str  # "object" | "description"
    category: str
    instance_ids: list[int]  # every valid target instance
    description: str = ""  # the language goal of a "description" task
    room_types: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"task kind must be one of {KINDS}, got {self.kind!r}")
        if not self.instance_ids:
            raise ValueError(f"task {self.category!r} has no target instance")
        if self.kind == "description" and (len(self.instance_ids) != 1 or not self.description):
            raise ValueError("a description task names exactly one instance and has a description")
        self.instance_ids = [int(i) for i in self.instance_ids]

    @property
    def goal_text(self) -> str:
        """The text prompt given to the agent: the category, or the description."""
        return self.description if self.kind == "description" else self.category

    def to_json(self) -> dict:
        return {"kind": self.kind, "category": self.category, "instance_ids": list(self.instance_ids),
                "description": self.description, "room_types": list(self.room_types)}

    @classmethod
    def from_json(cls, d: dict) -> Task:
        return cls(str(d["kind"]), str(d["category"]), [int(i) for i in d["instance_ids"]],
                   str(d.get("description", "")), [str(r) for r in d.get("room_types", [])])


@dataclass
class Episode:
    episode_id: str
    split: str
    index: int
    scene: dict[str, Any]
    start_poses: list[tuple[float, float, float]]
    tasks: list[Task]
    seed: int = 0
    success_radius_m: float = 1.0
    step_budget: int = 500
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def num_agents(self) -> int:
        return len(self.start_poses)

    def to_json(self) -> dict:
        return {
            "format": FORMAT, "version": VERSION, "episode_id": self.episode_id, "split": self.split,
            "index": self.index, "seed": self.seed, "scene": dict(self.scene), "num_agents": self.num_agents,
            "start_poses": [{"agent_id": k, "position": [float(x), float(y), 0.0], "heading_rad": float(t)}
                            for k, (x, y, t) in enumerate(self.start_poses)],
            "tasks": [t.to_json() for t in self.tasks],
            "success_radius_m": self.success_radius_m, "step_budget": self.step_budget, "info": dict(self.info),
        }

    @classmethod
    def from_json(cls, d: dict) -> Episode:
        if d.get("format") != FORMAT or int(d.get("version", -1)) != VERSION:
            raise ValueError(f"not a {FORMAT} version {VERSION} record (format={d.get('format')!r}, "
                             f"version={d.get('version')!r})")
        try:
            poses = sorted(d["start_poses"], key=lambda p: int(p["agent_id"]))
            ep = cls(
                episode_id=str(d["episode_id"]), split=str(d["split"]), index=int(d["index"]), scene=dict(d["scene"]),
                start_poses=[(float(p["position"][0]), float(p["position"][1]), float(p["heading_rad"]))
                             for p in poses],
                tasks=[Task.from_json(t) for t in d["tasks"]], seed=int(d.get("seed", 0)),
                success_radius_m=float(d.get("success_radius_m", 1.0)), step_budget=int(d.get("step_budget", 500)),
                info=dict(d.get("info", {})),
            )
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"malformed episode record: {exc!r}") from exc
        if not ep.start_poses or not ep.tasks:
            raise ValueError(f"episode {ep.episode_id}: needs start poses and tasks")
        return ep

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_json(), indent=1))
        return path

    @classmethod
    def load(cls, path: str | Path) -> Episode:
        return cls.from_json(json.loads(Path(path).read_text()))

    def load_scene(self, verify: bool = True):
        """The episode's scene: regenerated from its seed, or loaded from its path / glb."""
        from goalvlm.sim.scene import Scene

        spec = self.scene
        if "path" in spec:
            scene = Scene.load(spec["path"])
        elif "glb" in spec:
            scene = Scene.from_glb(spec["glb"], spec["metadata"])
        elif spec.get("generator") == HOUSE_GENERATOR and "seed" in spec:
            from goalvlm.sim.house import generate_house

            scene = generate_house(int(spec["seed"]), **spec.get("options", {}))
        else:
            raise ValueError(f"episode {self.episode_id}: cannot make a scene from {spec!r}")
        expected = spec.get("content_hash")
        if verify and expected and scene.content_hash() != expected:
            raise ValueError(f"episode {self.episode_id}: the scene differs from the one the episode was made in "
                             f"(content hash mismatch; was the house generator changed?)")
        return scene


    def make_world(self, cfg=None, scene=None, seed: int | None = None, **kwargs):
        """A :class:`goalvlm.sim.world.World` at this episode's start (``scene`` defaults to
        :meth:`load_scene`; ``seed`` seeds the actuation noise, default the episode's seed)."""
        from goalvlm.sim.world import World

        return World(scene if scene is not None else self.load_scene(), cfg, num_agents=self.num_agents,
                     seed=self.seed if seed is None else seed, start_poses=self.start_poses, **kwargs)


def scene_seed(split: str, index: int, world: str = "default") -> int:
    """The house seed of episode ``index`` of ``split`` in ``world`` (ranges in the module doc)."""
    seeds = world_setting(world).scene_seeds
    if split not in seeds:
        raise ValueError(f"split must be one of {sorted(seeds)}, got {split!r}")
    lo, hi = seeds[split]
    if not 0 <= index < hi - lo:
        raise ValueError(f"split {split} has episodes 0..{hi - lo - 1}, got {index}")
    return lo + int(index)


def room_raster(scene, nav: NavigationGrid) -> np.ndarray:
    """The room id of every cell of ``nav``'s grid (0 outside every room)."""
    raster = np.zeros(nav.shape, np.int32)
    for room in scene.rooms:
        x0, y0, x1, y1 = room.bounds
        r0, c0 = nav.to_cell(x0, y0)
        r1, c1 = nav.to_cell(x1, y1)
        raster[max(r0, 0):r1 + 1, max(c0, 0):c1 + 1] = room.room_id
    return raster


def success_rooms(scene, nav: NavigationGrid, component: int, instance_ids: list[int],
                  radius: float) -> dict[int, set[int]]:
    """instance id -> the rooms its success region reaches (in ``component``): where a team can stand to
    find it, a room beyond a wall included when the region reaches through it."""
    raster = room_raster(scene, nav)
    in_component = nav.components == component
    return {i: {int(r) for r in np.unique(raster[nav.success_region([i], radius) & in_component])} - {0}
            for i in instance_ids}


def _reachable_targets(scene, nav: NavigationGrid, component: int, radius: float) -> dict[int, int]:
    """instance id -> number of success-region cells in ``component`` (only instances with some)."""
    out = {}
    in_component = nav.components == component
    for iid in sorted(scene.instances):
        if scene.instances[iid].category in NON_TARGET_CATEGORIES:
            continue
        region = nav.success_region([iid], radius)
        n = int(np.count_nonzero(region & in_component))
        if n:
            out[iid] = n
    return out


def _room_of(inst) -> int:
    return int(getattr(inst, "room_id", -1))


def room_hops(scene) -> np.ndarray:
    """Doorways (doors and open gaps) on the path through fewest of them between every two rooms, indexed
    by room id (``inf`` where no path joins them)."""
    n = max((r.room_id for r in scene.rooms), default=0) + 1
    links = np.zeros((n, n))
    for d in scene.doors:
        a, b = d.rooms
        links[a, b] = links[b, a] = 1.0
    return shortest_path(csr_matrix(links), directed=False, unweighted=True)


def sample_tasks(scene, reachable: list[int], rng: np.random.Generator, num_tasks: int,
                 start_xy: tuple[float, float] | None = None, start_room: int = -1,
                 near_start: frozenset[int] = frozenset(),
                 target_hops: tuple[int, int] | None = None,
                 reach_rooms: dict[int, set[int]] | None = None) -> list[Task]:
    """A spread-out chain of ``num_tasks`` subtasks over the reachable instances (see the module doc).

    Candidates are weighted down when they share a room with the previous target, when their category
    was already used, and when they are within ``NEAR_M`` of the previous target (or the start); the
    first task never has an instance in ``near_start`` (already satisfied from the start). With
    ``target_hops`` ``(lo, hi)``, a candidate is drawn ``OFF_HOPS_WEIGHT`` times as often when some room its
    success region reaches (``reach_rooms``, default the instances' own rooms) is fewer than ``lo``, or
    every such room more than ``hi``, doorways (``room_hops``) from the previous target's rooms (or the
    start's)."""
    if not reachable:
        raise ValueError("no reachable target instance in this scene")
    instances = scene.instances
    by_category: dict[str, list[int]] = {}
    for iid in reachable:
        by_category.setdefault(instances[iid].category, []).append(iid)
    descriptions: dict[str, int] = {}
    for inst in instances.values():  # a description must name one instance of the whole house
        descriptions[inst.description] = descriptions.get(inst.description, 0) + 1
    centre = {iid: np.asarray(instances[iid].bbox_min[:2] + instances[iid].bbox_max[:2]) / 2.0 for iid in reachable}

    tasks: list[Task] = []
    used_categories: set[str] = set()
    used_targets: set[tuple[str, tuple[int, ...]]] = set()
    prev_room, prev_target = start_room, None
    hops = room_hops(scene) if target_hops is not None else None
    prev_rooms = {start_room} if start_room >= 0 else set()
    prev_points = [np.asarray(start_xy, float)] if start_xy is not None else []
    for position in range(num_tasks):
        kind = KINDS[int(rng.integers(len(KINDS)))]
        candidates: list[tuple[float, Task]] = []
        for k in (kind, *[k for k in KINDS if k != kind]):  # the drawn kind first, the other if it has none
            for category in sorted(by_category):
                ids = by_category[category]
                if k == "object":
                    options = [(ids, "")]
                else:
                    options = [([i], instances[i].description) for i in ids
                               if instances[i].description and descriptions[instances[i].description] == 1]
                for target, text in options:
                    key = (k, tuple(target))
                    if key in used_targets or key == prev_target:
                        continue
                    if position == 0 and near_start.intersection(target):
                        continue
                    rooms = {_room_of(instances[i]) for i in target}
                    weight = (0.15 if prev_room in rooms else 1.0) * (0.05 if category in used_categories else 1.0)
                    if prev_points and min(float(np.linalg.norm(centre[i] - p)) for i in target
                                           for p in prev_points) < NEAR_M:
                        weight *= 0.1
                    if hops is not None and prev_rooms:
                        near = set().union(*(reach_rooms.get(i, set()) for i in target)) if reach_rooms else rooms
                        h = min((hops[a, b] for a in prev_rooms for b in near if b >= 0), default=None)
                        if h is not None and not target_hops[0] <= h <= target_hops[1]:
                            weight *= OFF_HOPS_WEIGHT
                    room_types = sorted({getattr(instances[i], "room_type", "") for i in target} - {""})
                    candidates.append((weight, Task(k, category, list(target), text, room_types)))
            if candidates:
                break
        if not candidates:  # a tiny scene: allow repeating targets, never the same one twice in a row
            for category in sorted(by_category):
                key = ("object", tuple(by_category[category]))
                if key != prev_target:
                    candidates.append((1.0, Task("object", category, list(by_category[category]))))
        if not candidates:
            raise ValueError("the scene has too few reachable targets for a chain of subtasks")
        weights = np.array([w for w, _ in candidates])
        task = candidates[int(rng.choice(len(candidates), p=weights / weights.sum()))][1]
        tasks.append(task)
        used_categories.add(task.category)
        used_targets.add((task.kind, tuple(task.instance_ids)))
        prev_target = (task.kind, tuple(task.instance_ids))
        rooms = {_room_of(instances[i]) for i in task.instance_ids}
        prev_rooms = {r for r in rooms if r >= 0}
        prev_room = rooms.pop() if len(rooms) == 1 else -2  # a category spread over rooms: no preference
        prev_points = [centre[i] for i in task.instance_ids]
    return tasks


def episode_from_scene(
    scene,
    split: str,
    index: int,
    num_agents: int = 2,
    seed: int | None = None,
    scene_spec: dict[str, Any] | None = None,
    nav: NavigationGrid | None = None,
    success_radius_m: float = 1.0,
    step_budget: int = 500,
    agent_radius: float = 0.17,
    with_geodesics: bool = True,
    world: str = "default",
) -> Episode:
    """Sample one episode in a given scene (the generator's house, a saved scene, a glb), with ``world``'s
    chain length and target spacing."""
    setting = world_setting(world)
    if split not in SPLIT_CODES:
        raise ValueError(f"split must be one of {sorted(SPLIT_CODES)}, got {split!r}")
    if num_agents < 1:
        raise ValueError(f"need at least one agent, got {num_agents}")
    ep_seed = 0 if seed is None else int(seed)
    rng = np.random.default_rng([SPLIT_CODES[split], int(index), ep_seed])
    nav = nav or NavigationGrid(scene, agent_radius=agent_radius)
    component = nav.largest_component()
    if component == 0:
        raise ValueError("the scene has no navigable area")
    reachable = _reachable_targets(scene, nav, component, success_radius_m)
    # every team size plays the same episode: the tasks and the first agents' starts are drawn for a team
    # of EPISODE_TEAM_SIZE, a smaller team is its first agents, a larger one adds teammates from a stream
    # of its own (drawn for num_agents, the tasks -- which follow the starts in one stream -- would differ
    # between N=1 and N=2, and an ablation of the team size would compare different episodes)
    starts = place_agents(nav, EPISODE_TEAM_SIZE, rng, component=component)
    room = scene.room_at(starts[0][0], starts[0][1]) if hasattr(scene, "room_at") else None
    num_tasks = int(rng.integers(setting.tasks[0], setting.tasks[1] + 1))
    # targets that any agent would already satisfy (with some margin) from where it starts
    near_start = frozenset(i for i in reachable for x, y, _ in starts
                           if nav.distance_to_instances(x, y, [i]) <= success_radius_m + 0.5)
    reach_rooms = (success_rooms(scene, nav, component, sorted(reachable), success_radius_m)
                   if setting.target_hops is not None else None)
    tasks = sample_tasks(scene, sorted(reachable), rng, num_tasks, start_xy=starts[0][:2],
                         start_room=room.room_id if room else -1, near_start=near_start,
                         target_hops=setting.target_hops, reach_rooms=reach_rooms)
    if num_agents <= len(starts):
        starts = starts[:num_agents]
    else:
        more = np.random.default_rng([SPLIT_CODES[split], int(index), ep_seed, TEAMMATE_STREAM])
        starts = add_teammates(nav, starts, num_agents, more)
    info: dict[str, Any] = {}
    if with_geodesics:
        info["start_geodesic_m"] = [round(nav.geodesic_distance(starts[0][:2], t.instance_ids, success_radius_m), 3)
                                    for t in tasks]
        if not all(math.isfinite(d) for d in info["start_geodesic_m"]):
            raise AssertionError("a sampled target is unreachable; the reachability filter is broken")
    spec = dict(scene_spec) if scene_spec is not None else {"seed": getattr(scene, "seed", None)}
    return Episode(
        episode_id=("" if world == "default" else f"{world}_") + f"{split}_{int(index):05d}"
        + ("" if seed is None else f"_s{ep_seed}"), split=split,
        index=int(index), scene=spec, start_poses=starts, tasks=tasks, seed=ep_seed,
        success_radius_m=success_radius_m, step_budget=step_budget, info=info,
    )


def generate_episode(split: str, index: int, num_agents: int = 2, seed: int | None = None,
                     house: Callable[[int], Any] | None = None, world: str = "default", **kwargs) -> Episode:
    """Episode ``index`` of ``split`` in ``world``: the house of seed ``scene_seed(split, index, world)``
    (made by ``house``, default the world's generator), tasks and starts sampled with ``seed`` (default 0).
    Same arguments, same episode."""
    setting = world_setting(world)
    s_seed = scene_seed(split, index, world)
    scene = (house or setting.make_house)(s_seed)
    spec: dict[str, Any] = {"generator": HOUSE_GENERATOR, "seed": s_seed}
    if setting.house:
        spec["options"] = dict(setting.house)
    if hasattr(scene, "content_hash"):
        spec["content_hash"] = scene.content_hash()
    return episode_from_scene(scene, split, index, num_agents, seed, scene_spec=spec, world=world, **kwargs)


def generate_split(split: str, n: int, num_agents: int = 2, seed: int | None = None, start: int = 0,
                   **kwargs) -> list[Episode]:
    """Episodes ``start .. start + n - 1`` of ``split``."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    return [generate_episode(split, start + i, num_agents, seed, **kwargs) for i in range(n)]


def save_episodes(episodes: list[Episode], path: str | Path) -> Path:
    """Many episodes in one JSON file: ``{"format": "goalvlm.episodes", "version": 1, "episodes": [...]}``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"format": FORMAT + "s", "version": VERSION,
                                "episodes": [e.to_json() for e in episodes]}, indent=1))
    return path


def load_episodes(path: str | Path) -> list[Episode]:
    data = json.loads(Path(path).read_text())
    if isinstance(data, dict) and data.get("format") == FORMAT:
        return [Episode.from_json(data)]
    if not isinstance(data, dict) or data.get("format") != FORMAT + "s":
        raise ValueError(f"{path}: not a {FORMAT} or {FORMAT}s file")
    return [Episode.from_json(e) for e in data["episodes"]]
