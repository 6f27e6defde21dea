"""Which term of the frontier utility points toward the goal? A diagnostic on the simulator's ground truth.

``record_choices`` runs episodes with the goalvlm policy and logs every frontier choice with each frontier's
geodesic distance to the goal (``FrontierChoice``); ``summarise`` scores each *scorer* -- the nearest
frontier, the reasoner, the value map, the policy's own utility, a seeded random pick -- by how often its best
frontier is the one nearest the goal, and by its regret: walk to the frontier plus the frontier's distance to
the goal, minus the best such sum. Over the K candidates the utility chose among, and over every frontier;
over all choices and (``by_position``) over the first subtasks' and the later subtasks' apart.

    python -m goalvlm.evaluation.scorers --split train --first 0 --episodes 8
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Iterable

import numpy as np

from goalvlm.agent import FrontierChoice

Scorer = Callable[[FrontierChoice, list[int], np.random.Generator], int | None]


def _best(values: list[float] | None, among: list[int], largest: bool = True) -> int | None:
    if values is None:
        return None
    v = np.array([values[i] for i in among], dtype=np.float64)
    return among[int(np.argmax(v) if largest else np.argmin(v))]


SCORERS: dict[str, Scorer] = {
    "nearest": lambda c, among, rng: _best(c.distance_m, among, largest=False),
    "reasoner": lambda c, among, rng: _best(c.reasoner, among),
    "value map": lambda c, among, rng: _best(c.value_map, among),
    "random": lambda c, among, rng: among[int(rng.integers(len(among)))],
}


def summarise(choices: Iterable[FrontierChoice], seed: int = 0) -> dict[str, dict[str, dict[str, float]]]:
    """``{"candidates" | "every frontier": {scorer: {"goal_nearest", "regret_m", "n"}}}`` over the choices
    with at least two frontiers, all at a finite distance from the goal. The policy's own pick ("utility")
    is scored over the candidates only (it chose among them)."""
    rng = np.random.default_rng(seed)
    tallies: dict[str, dict[str, list[tuple[bool, float]]]] = {"candidates": {}, "every frontier": {}}
    for c in choices:
        if c.goal_m is None or not all(math.isfinite(g) for g in c.goal_m):
            continue
        goal_m = np.array(c.goal_m)
        total = np.array(c.distance_m) + goal_m
        for scope, among in (("candidates", c.candidates), ("every frontier", list(range(len(goal_m))))):
            if len(among) < 2:
                continue
            picks = {name: scorer(c, among, rng) for name, scorer in SCORERS.items()}
            if scope == "candidates":
                picks["utility"] = c.chosen
            best_goal = goal_m[among].min()
            best_total = total[among].min()
            for name, i in picks.items():
                if i is not None:
                    tallies[scope].setdefault(name, []).append((bool(goal_m[i] == best_goal),
                                                                float(total[i] - best_total)))
    return {scope: {name: {"goal_nearest": float(np.mean([h for h, _ in rows])),
                           "regret_m": float(np.mean([r for _, r in rows])), "n": len(rows)}
                    for name, rows in by_name.items()}
            for scope, by_name in tallies.items()}


def by_position(choices: Iterable[FrontierChoice], seed: int = 0) -> dict[str, dict]:
    """``summarise`` of the first subtasks' choices and of the later subtasks' apart: on a later subtask
    the house is mostly mapped and the reasoner sees landmarks near most frontiers; on a first one it
    rarely does."""
    choices = list(choices)
    return {"first subtask": summarise([c for c in choices if c.position == 0], seed),
            "later subtasks": summarise([c for c in choices if c.position is not None and c.position > 0], seed)}


def record_choices(split: str, first: int, episodes: int, agents: int = 2, seed: int | None = None,
                   max_subtasks: int | None = None) -> list[FrontierChoice]:
    """Every goalvlm frontier choice of ``episodes`` episodes of ``split`` from index ``first`` (the config of
    ``goalvlm eval``: environment overrides apply)."""
    from goalvlm.evaluation.runner import config_for, load_episode, run_episode

    options = {"split": split, "agents": agents, "seed": seed, "max_subtasks": max_subtasks}
    cfg = config_for(options)
    log: list[FrontierChoice] = []
    for index in range(first, first + episodes):
        episode, scene = load_episode(options, index)
        run_episode(episode, cfg, scene=scene, choice_log=log)
    return log


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--split", default="train", choices=["train", "val", "test"])
    parser.add_argument("--first", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--agents", type=int, default=2)
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--max-subtasks", type=int, default=None)
    args = parser.parse_args(argv)
    log = record_choices(args.split, args.first, args.episodes, args.agents, args.seed, args.max_subtasks)
    print(json.dumps({"choices": len(log), **summarise(log), "by position": by_position(log)}, indent=2))


if __name__ == "__main__":
    main()
