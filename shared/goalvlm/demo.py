"""``goalvlm demo``: one short GOAT-style episode in the embedded world with the library's policy.

Writes, under ``--out``: ``episode.png`` (top-down house with targets and trajectories, and the team's fused
map), ``summary.json`` (per-subtask success, SPL, DTG, why each agent stopped) and ``episode.json`` (the
episode itself, replayable). ``--synthetic`` runs the mapper alone on an analytic house instead
(``goalvlm.synthetic_demo``).

The distributed version of the same job (every service a process, over Zenoh) is ``goalvlm run``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import get_args

from goalvlm.cli_args import int_range
from goalvlm.config import PolicyName


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="goalvlm demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--split", default="val", choices=["train", "val", "test"])
    p.add_argument("--index", type=int_range(0, 99_999), default=0, help="episode index in the split")
    p.add_argument("--agents", type=int_range(1, 64), default=2)
    p.add_argument("--subtasks", type=int_range(1), default=3, help="play the first K subtasks")
    p.add_argument("--step-budget", type=int_range(1, 100_000), default=500,
                   help="steps per subtask (default: the evaluation's, 500)")
    p.add_argument("--policy", default="goalvlm", choices=get_args(PolicyName))
    p.add_argument("--synthetic", action="store_true", help="the analytic mapper walk (no simulator)")
    args = p.parse_args(argv)
    if args.synthetic:
        from goalvlm.synthetic_demo import main as synthetic_main

        return synthetic_main(["--out", args.out])

    from goalvlm.evaluation.pictures import draw_episode
    from goalvlm.evaluation.runner import EpisodeTrace, config_for, run_episode
    from goalvlm.sim.episodes import generate_episode

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    options = {"split": args.split, "agents": args.agents, "policy": args.policy, "step_budget": args.step_budget}
    cfg = config_for(options)
    t0 = time.perf_counter()
    episode = generate_episode(args.split, args.index, num_agents=args.agents)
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
    for s in summary["subtasks"]:
        print(f"  {'OK  ' if s['success'] else 'FAIL'} {s['goal'][:60]:<60} SPL {s['spl']:.2f} steps {s['steps']}")
    sr = sum(s.success for s in result.subtasks) / len(result.subtasks)
    print(f"SR {sr:.2f} in {summary['wall_s']:.0f} s -> {out / 'episode.png'}, {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
