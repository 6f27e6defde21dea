"""``goalvlm eval houses``: how big a world's houses are and how far its targets lie, from the generator alone
(no policy runs).

    goalvlm eval houses --world large --split val --first 0 --episodes 50 [--json FILE]

Per episode: the navigable area (the start's connected component), the rooms (hallways included) and
the chain length. Per subtask, along the *oracle chain* -- agent 0 walks the shortest path from its start
into the first target's success region, from there into the second's, and so on: where a team that never
errs would stand when each subtask begins -- the geodesic length of that leg, the doorways it crosses (a
change of room along the path) and how many rooms away the target is: doorways on the door graph from the
leg's first room to the nearest room a target's success region reaches (1 m, measured through walls:
``goalvlm.sim.episodes.success_rooms`` and ``room_hops``, what the large world's episodes are drawn by).
The first leg is reported apart: later legs of a real run start wherever the team stopped.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from goalvlm.cli_args import SPLITS, WORLD_NAMES, ArgumentParser, CliError, check_episode_range, int_range


def _rooms_along(scene, path: list[tuple[float, float]]) -> list[int]:
    """The rooms a path passes through, in order, each stay once."""
    out: list[int] = []
    for x, y in path:
        room = scene.room_at(x, y)
        if room is not None and (not out or out[-1] != room.room_id):
            out.append(room.room_id)
    return out


def episode_statistics(episode, scene, nav=None) -> dict[str, Any]:
    """The module doc's figures for one episode in its scene (``nav``: its navigable grid, made if not given)."""
    from goalvlm.sim.episodes import room_hops, success_rooms
    from goalvlm.sim.navigation import NavigationGrid

    nav = nav or NavigationGrid(scene)
    x, y, _ = episode.start_poses[0]
    component = nav.component_at(x, y)
    hops = room_hops(scene)
    legs = []
    here = (x, y)
    for task in episode.tasks:
        path = nav.shortest_path(here, task.instance_ids, episode.success_radius_m)
        if not path:
            raise ValueError(f"{episode.episode_id}: a target of {task.goal_text!r} is unreachable")
        rooms = _rooms_along(scene, [here, *path])
        length = nav.geodesic_distance(here, task.instance_ids, episode.success_radius_m)
        targets = set().union(*success_rooms(scene, nav, component, task.instance_ids,
                                             episode.success_radius_m).values())
        apart = min((hops[rooms[0], r] for r in targets), default=np.inf) if rooms else np.inf
        legs.append({"geodesic_m": round(float(length), 3), "doorways": max(0, len(rooms) - 1),
                     "room_hops": float(apart)})
        here = path[-1]
    return {
        "episode_id": episode.episode_id,
        "scene_seed": episode.scene.get("seed"),
        "navigable_m2": round(float(np.count_nonzero(nav.components == component)) * nav.resolution ** 2, 2),
        "rooms": len(scene.rooms),
        "hallways": sum(r.room_type == "hallway" for r in scene.rooms),
        "chain_length": len(episode.tasks),
        "legs": legs,
    }


def _describe(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    return {"mean": round(float(v.mean()), 3), "min": round(float(v.min()), 3),
            "p10": round(float(np.percentile(v, 10)), 3), "median": round(float(np.median(v)), 3),
            "p90": round(float(np.percentile(v, 90)), 3), "max": round(float(v.max()), 3)}


def summarise(stats: list[dict[str, Any]]) -> dict[str, Any]:
    """Distributions (mean, min, 10th percentile, median, 90th, max) over episodes and over legs."""
    if not stats:
        raise ValueError("no episode to summarise")
    first = [e["legs"][0] for e in stats]
    legs = [leg for e in stats for leg in e["legs"]]
    out: dict[str, Any] = {"episodes": len(stats), "subtasks": len(legs)}
    for key in ("navigable_m2", "rooms", "hallways", "chain_length"):
        out[key] = _describe([e[key] for e in stats])
    for name, group in (("first_leg", first), ("every_leg", legs)):
        out[name] = {key: _describe([leg[key] for leg in group]) for key in ("geodesic_m", "doorways", "room_hops")}
    return out


def house_statistics(world: str, split: str, first: int, count: int) -> dict[str, Any]:
    """Episodes ``first .. first + count - 1`` of ``split`` in ``world``: each one's figures and their summary."""
    from goalvlm.sim.episodes import generate_episode, world_setting

    setting = world_setting(world)
    stats = []
    for index in range(first, first + count):
        houses: dict[int, Any] = {}

        def house(seed: int, houses: dict[int, Any] = houses):
            houses[seed] = setting.make_house(seed)
            return houses[seed]

        episode = generate_episode(split, index, world=world, house=house)
        stats.append(episode_statistics(episode, next(iter(houses.values()))))
    return {"world": world, "split": split, "first": first, "summary": summarise(stats), "episodes": stats}


def summary_table(result: dict[str, Any]) -> str:
    s = result["summary"]
    rows = [("navigable area (m^2)", s["navigable_m2"]), ("rooms (hallways included)", s["rooms"]),
            ("hallways", s["hallways"]), ("chain length", s["chain_length"])]
    for name, label in (("first_leg", "first subtask"), ("every_leg", "every subtask (oracle chain)")):
        rows += [(f"{label}: geodesic (m)", s[name]["geodesic_m"]), (f"{label}: doorways crossed",
                                                                      s[name]["doorways"]),
                 (f"{label}: rooms away (door graph)", s[name]["room_hops"])]
    last = result["first"] + s["episodes"] - 1
    lines = [f"world {result['world']}, {result['split']} {result['first']}-{last} ({s['episodes']} episodes, "
             f"{s['subtasks']} subtasks)", "", "| | mean | min | p10 | median | p90 | max |",
             "|---|---|---|---|---|---|---|"]
    for label, d in rows:
        lines.append(f"| {label} | " + " | ".join(f"{d[k]:.2f}" for k in ("mean", "min", "p10", "median", "p90", "max"))
                     + " |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="goalvlm eval houses", description=__doc__.split("\n\n")[0])
    p.add_argument("--world", default="default", choices=WORLD_NAMES, help="houses and episodes")
    p.add_argument("--split", default="val", choices=SPLITS, help="episode split")
    p.add_argument("--first", type=int_range(0), default=0, help="index of the first episode of the split")
    p.add_argument("--episodes", type=int_range(1, 100_000), default=50, help="episodes to measure")
    p.add_argument("--json", default=None, help="also write every episode's figures to this JSON file "
                                                 "(default: none)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        check_episode_range(args.split, args.first, args.episodes, world=args.world)
        if args.json and Path(args.json).is_dir():
            raise CliError(f"--json {args.json} is a folder; give a file name")
    except CliError as exc:
        print(f"goalvlm eval houses: {exc}", file=sys.stderr)
        return exc.code
    result = house_statistics(args.world, args.split, args.first, args.episodes)
    print(summary_table(result))
    if args.json:
        from goalvlm.evaluation.store import atomic_write_json

        atomic_write_json(Path(args.json), result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
