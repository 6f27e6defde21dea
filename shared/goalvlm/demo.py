"""``goalvlm demo``: one short GOAT-style episode in the embedded world with the library's policy.

Writes, under ``--out``: ``episode.png`` (top-down house with targets and trajectories, and the team's fused
map), ``summary.json`` (per-subtask success, SPL, DTG, why each agent stopped) and ``episode.json`` (the
episode itself, replayable). ``--synthetic`` runs the mapper alone on an analytic house instead
(``goalvlm.synthetic_demo``).

The distributed version of the same job (every service a process, over Zenoh) is ``goalvlm run``.

Running the same demo again into the same folder replaces its files; a folder that holds anything else (or a
demo with other options) is refused unless --overwrite is given.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, get_args

from goalvlm.cli_args import (
    SPLITS,
    WORLD_NAMES,
    ArgumentParser,
    CliError,
    check_episode_range,
    check_out_dir,
    create_out_dir,
    int_range,
    load_config,
)
from goalvlm.config import PolicyName

RUN_CONFIG = "run_config.json"
# what either demo writes: --overwrite removes these, and a folder holding nothing else may be rerun
ARTEFACTS = (RUN_CONFIG, "episode.json", "episode.png", "summary.json", "map.png", "value_map.png",
             "value_ucb.png")


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="goalvlm demo", description=__doc__)
    p.add_argument("--out", default="runs/demo", help="folder for the picture and the JSON files")
    p.add_argument("--overwrite", action="store_true", help="replace what --out holds instead of refusing")
    p.add_argument("--split", default="val", choices=SPLITS, help="episode split")
    p.add_argument("--world", default="default", choices=WORLD_NAMES, help="houses and episodes (as goalvlm eval's)")
    p.add_argument("--index", type=int_range(0, 99_999), default=0, help="episode index in the split")
    p.add_argument("--agents", type=int_range(1, 64), default=2, help="agents in the team")
    p.add_argument("--subtasks", type=int_range(1), default=3, help="play the first K subtasks")
    p.add_argument("--step-budget", type=int_range(1, 100_000), default=500,
                   help="steps per subtask (default: the evaluation's, 500)")
    p.add_argument("--policy", default="goalvlm", choices=get_args(PolicyName), help="navigation policy")
    p.add_argument("--synthetic", action="store_true", help="the analytic mapper walk (no simulator)")
    return p


def _demo_folder(out: Path, options: dict[str, Any]) -> bool:
    """Whether ``out`` holds only a demo's files, of these options (or of a demo that did not finish)."""
    if not out.is_dir():
        return False
    if any(entry.name not in ARTEFACTS for entry in out.iterdir()):
        return False
    try:
        recorded = json.loads((out / RUN_CONFIG).read_text())
    except FileNotFoundError:
        return True
    except (OSError, json.JSONDecodeError):
        return False
    return recorded == options


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except CliError as exc:
        print(f"goalvlm demo: {exc}", file=sys.stderr)
        return exc.code


def _prepare(out: Path, options: dict[str, Any], overwrite: bool) -> None:
    try:
        reusable = _demo_folder(out, options)
    except OSError:
        reusable = False
    check_out_dir(out, overwrite=overwrite, reusable=reusable, holds=" and holds no demo of these options")
    create_out_dir(out, ARTEFACTS if overwrite or reusable else ())


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.synthetic:
        options: dict[str, Any] = {"synthetic": True}
        load_config(None)  # the GOALVLM_ environment applies here too
        _prepare(out, options, args.overwrite)
        from goalvlm.synthetic_demo import main as synthetic_main

        rc = synthetic_main(["--out", args.out])
        if rc == 0:
            (out / RUN_CONFIG).write_text(json.dumps(options, indent=2))
        return rc
    options = {"split": args.split, "index": args.index, "agents": args.agents, "subtasks": args.subtasks,
               "policy": args.policy, "step_budget": args.step_budget}
    if args.world != "default":  # a folder of a default demo reruns as before
        options["world"] = args.world
    from goalvlm.evaluation.runner import config_for

    cfg = load_config(None, lambda: config_for(options))  # the GOALVLM_ environment applies here too
    check_episode_range(args.split, args.index, 1, "--index", world=args.world)
    _prepare(out, options, args.overwrite)

    from goalvlm.evaluation.pictures import draw_episode
    from goalvlm.evaluation.runner import EpisodeTrace, run_episode
    from goalvlm.sim.episodes import generate_episode

    t0 = time.perf_counter()
    episode = generate_episode(args.split, args.index, num_agents=args.agents, world=args.world)
    episode.tasks = episode.tasks[: args.subtasks]
    episode.save(out / "episode.json")
    print(f"episode {episode.episode_id}: {args.agents} agents, {len(episode.tasks)} subtasks:")
    for k, t in enumerate(episode.tasks):
        print(f"  {k + 1}. {t.goal_text}")
    trace = EpisodeTrace()
    result, stats = run_episode(episode, cfg, trace=trace)
    draw_episode(out / "episode.png", episode, trace, result)
    summary = {
        "episode_id": result.episode_id, "wall_s": round(time.perf_counter() - t0, 2), **stats,
        "subtasks": [{"goal": s.goal_text, "success": s.success, "spl": round(s.spl, 3),
                      "dtg_m": None if s.dtg == float("inf") else round(s.dtg, 2), "steps": s.steps,
                      "stop_reason": s.stop_reason, "why": s.extra.get("stop_why", "")} for s in result.subtasks],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / RUN_CONFIG).write_text(json.dumps(options, indent=2))
    for s in summary["subtasks"]:
        print(f"  {'OK  ' if s['success'] else 'FAIL'} {s['goal'][:60]:<60} SPL {s['spl']:.2f} steps {s['steps']}")
    sr = sum(s.success for s in result.subtasks) / len(result.subtasks)
    print(f"SR {sr:.2f} in {summary['wall_s']:.0f} s -> {out / 'episode.png'}, {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
