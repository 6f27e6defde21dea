"""``goalvlm eval``: evaluate a policy on generated GOAT-style episodes, in parallel, resumably.

    goalvlm eval --split val --episodes 50 --agents 2 --workers 2 --out runs/NAME
    goalvlm eval compare runs/A runs/B ...

Running the same command again resumes: finished episodes are kept, the rest are run. A folder that holds
a run of another configuration (or anything else) is refused unless --overwrite replaces it.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import hashlib
import multiprocessing as mp
import os
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any, get_args

from goalvlm.cli_args import (
    SECRET_WORDS,
    SPLITS,
    WORLD_NAMES,
    ArgumentParser,
    CliError,
    check_episode_range,
    check_out_dir,
    create_out_dir,
    error_text,
    int_range,
    load_config,
)
from goalvlm.config import Allocation, DetectorBackend, OracleDetector, OracleReasoner, PolicyName, ReasonerBackend
from goalvlm.evaluation.environment import current_environment, environment_id, git_revision, run_environment_ids
from goalvlm.evaluation.store import RUN_ARTEFACTS, RunStore

EXECUTORS = ("local", "ray")


def ray_address(text: str) -> str:
    from goalvlm.evaluation.cluster import parse_address

    try:
        return parse_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="goalvlm eval", description=__doc__)
    p.add_argument("--split", default="val", choices=SPLITS, help="episode split")
    p.add_argument("--world", default="default", choices=WORLD_NAMES,
                   help="houses and episodes: default (4-12 rooms, chains of 5-7), large (12-20 rooms on branching "
                        "hallways, targets 3-5 doorways apart, chains of 5-10)")
    p.add_argument("--episodes", type=int_range(1, 100_000), default=50, help="episodes to run")
    p.add_argument("--first", type=int_range(0), default=0, help="index of the first episode of the split")
    p.add_argument("--seed", type=int_range(0), default=None,
                   help="draw episodes from this generator seed (default: the split's own)")
    p.add_argument("--agents", type=int_range(1, 64), default=2, help="agents per team")
    p.add_argument("--workers", type=int_range(1, 256), default=2,
                   help="episodes run in parallel, one core each (with --executor ray and no --address: the CPUs "
                        "of the Ray started for the run)")
    p.add_argument("--executor", default="local", choices=EXECUTORS,
                   help="local: a process pool on this machine; ray: one Ray task per episode, on a Ray started "
                        "for the run or on the cluster at --address (the run folder is the same either way)")
    p.add_argument("--address", type=ray_address, default=None,
                   help="with --executor ray: the cluster's head, HOST:PORT or ray://HOST:PORT (default: start a "
                        "local Ray of --workers CPUs)")
    p.add_argument("--out", required=True, help="run folder (required; resumed when it holds this run)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run in --out (another configuration, or a fresh start) instead of refusing")
    p.add_argument("--policy", default="goalvlm", choices=get_args(PolicyName), help="navigation policy")
    p.add_argument("--no-reasoning", action="store_true", help="ablation: frontier utility from the value map only")
    p.add_argument("--no-memory", action="store_true", help="ablation: no object memory across subtasks")
    p.add_argument("--allocation", default="greedy", choices=get_args(Allocation),
                   help="how the team shares out frontiers")
    p.add_argument("--detector", default="sim", choices=get_args(DetectorBackend) + get_args(OracleDetector),
                   help="detector backend; oracle: the simulator's ground-truth masks without noise, "
                        "oracle-confirmation: the config's detector with its goal detections judged by ground truth "
                        "(upper bounds)")
    p.add_argument("--reasoner", default="prior", choices=get_args(ReasonerBackend) + get_args(OracleReasoner),
                   help="reasoner backend; oracle-semantic: frontiers ranked by their true room's affinity for the "
                        "goal, oracle-geodesic: by their true geodesic distance to the target (upper bounds: the "
                        "gate and the room still come from the config's reasoner)")
    p.add_argument("--config", default=None, help="YAML config file, overridden by GOALVLM_* variables "
                                                   "(default: the built-in settings)")
    p.add_argument("--step-budget", type=int_range(1, 100_000), default=None,
                   help="steps per subtask (default: the config's policy.step_budget, 500)")
    p.add_argument("--max-subtasks", type=int_range(1), default=None,
                   help="run only each episode's first N subtasks: more episodes' worth of subtasks played from "
                        "the same start by both sides of an A/B comparison (1: every subtask is paired) "
                        "(default: every subtask)")
    p.add_argument("--trajectory-pictures", type=int_range(0), default=3,
                   help="the first N episodes are drawn on the map")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def redacted(name: str, value: str) -> str:
    """A secret setting's value as it may be recorded: a digest (so a resumed run still notices another key),
    never the value."""
    last = name.upper().rsplit("__", 1)[-1]
    if not any(word in last.split("_") for word in SECRET_WORDS):
        return value
    return "redacted:sha256:" + hashlib.sha256(value.encode()).hexdigest()[:12]


def run_options(args: argparse.Namespace) -> dict[str, Any]:
    """Everything that changes the results; stored in the run folder and checked on resume.

    ``GOALVLM_*`` environment settings override the configuration in every worker, so they are part of it:
    recorded (only when there are any: a folder of a run without them resumes as before) and checked."""
    env = {k: redacted(k, v) for k, v in sorted(os.environ.items()) if k.upper().startswith("GOALVLM_")}
    chain = {"max_subtasks": args.max_subtasks} if args.max_subtasks is not None else {}  # old runs resume as before
    world = {"world": args.world} if args.world != "default" else {}
    return ({"env": env} if env else {}) | chain | world | {
        "split": args.split,
        "seed": args.seed,
        "agents": args.agents,
        "policy": args.policy,
        "reasoning": not args.no_reasoning,
        "memory": not args.no_memory,
        "allocation": args.allocation,
        "detector": args.detector,
        "reasoner": args.reasoner,
        "config": str(Path(args.config).resolve()) if args.config else None,
        "step_budget": args.step_budget,
    }


def check_executor(args: argparse.Namespace):
    """The ``ray`` module for ``--executor ray`` (None for the local pool), once the cluster at ``--address``
    answers: refused before anything is written."""
    if args.executor != "ray":
        if args.address is not None:
            raise CliError("--address names a Ray cluster: it needs --executor ray")
        return None
    from goalvlm.evaluation.cluster import check_reachable, import_ray

    ray = import_ray(local=args.address is None)
    if args.address is not None:
        check_reachable(args.address)
    return ray


def _worker_init() -> None:
    # each worker is one core's worth of work: no nested thread pools fighting over 2 cores
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    import cv2

    cv2.setNumThreads(1)  # OpenCV's own pool would put 2 threads per worker on each core


def _run_one(job: tuple[int, dict[str, Any], str, bool, str, dict[str, Any]]) -> dict[str, Any]:
    index, options, out, draw, revision, environment = job
    from goalvlm.evaluation.runner import run_episode_job

    record = run_episode_job(index, options, draw_trajectory=draw, out=out)
    record["git_revision"] = revision
    record["environment"] = environment
    record["environment_id"] = environment_id(environment)
    RunStore(out).write_episode(record["episode_id"], record)
    return record


@contextlib.contextmanager
def pool_results(workers: int, store: RunStore, jobs: list[tuple[int, bool]], options: dict[str, Any],
                 revision: str, environment: dict[str, Any]) -> Iterator[Iterator[dict[str, Any]]]:
    """The records of ``jobs`` as a local process pool finishes them (each worker writes its own); Ctrl-C
    stops the pool."""
    work = [(i, options, str(store.root), draw, revision, environment) for i, draw in jobs]
    workers = max(1, min(workers, len(work)))
    if workers == 1:
        _worker_init()
        yield map(_run_one, work)
        return
    pool = mp.get_context("spawn").Pool(workers, initializer=_worker_init)  # no forked torch/embree state
    try:
        yield pool.imap_unordered(_run_one, work)
    except KeyboardInterrupt:
        pool.terminate()
        raise
    finally:
        pool.close()
        pool.join()


@contextlib.contextmanager
def ray_results(ray: Any, address: str | None, cpus: int, store: RunStore, jobs: list[tuple[int, bool]],
                options: dict[str, Any], revision: str) -> Iterator[Iterator[dict[str, Any]]]:
    """The records of ``jobs`` as Ray tasks finish them (the driver writes them); leaving cancels the rest."""
    from goalvlm.evaluation.cluster import run_on_ray, start

    try:
        start(ray, address, cpus)
        with contextlib.closing(run_on_ray(ray, store, jobs, options, revision)) as results:
            yield results
    finally:
        ray.shutdown()


def run_revision(records: list[dict[str, Any]]) -> str:
    """The revision the episodes ran: workers import the code when a run starts, so each episode carries the
    revision of its invocation; a run resumed across commits says so instead of naming the last one."""
    counts = Counter(r.get("git_revision", "unknown") for r in records).most_common()
    if len(counts) <= 1:
        return counts[0][0] if counts else "unknown"
    return "mixed: " + ", ".join(f"{rev} ({n} episodes)" for rev, n in counts)


def prepare_run_folder(store: RunStore, options: dict[str, Any], overwrite: bool) -> None:
    """Check ``--out`` and only then write to it: a folder of this very run is resumed; one whose run never
    finished an episode (a failed start) is taken over; anything else needs ``overwrite``."""
    recorded = store.recorded_config()
    started = store.has_episodes()
    same = recorded is not None and store.same_config(recorded, options)
    if recorded is not None and not same and started and not overwrite:
        diff = sorted(k for k in set(recorded) | set(options) if recorded.get(k) != options.get(k))
        raise CliError(f"{store.root} holds a run with another configuration (differs in: {', '.join(diff)}): "
                       "give another --out, or --overwrite to replace it")
    holds = "" if recorded is not None else " and holds no goalvlm eval run"
    check_out_dir(store.root, overwrite=overwrite, reusable=recorded is not None and (same or not started),
                  holds=holds)
    replace = overwrite or (recorded is not None and not same)
    create_out_dir(store.root, RUN_ARTEFACTS if replace else ())
    store.check_config(options)


def evaluate(args: argparse.Namespace) -> int:
    from goalvlm.evaluation.runner import config_for, episode_id_for

    options = run_options(args)
    # the file and the GOALVLM_ environment: refused here, before any worker starts or anything is written
    cfg = load_config(args.config, lambda: config_for(options))
    check_episode_range(args.split, args.first, args.episodes, world=args.world)
    ray = check_executor(args)
    store = RunStore(args.out)
    prepare_run_folder(store, options, args.overwrite)
    indices = list(range(args.first, args.first + args.episodes))
    todo = [i for i in indices if not store.is_done(episode_id_for(options, i))]
    done_before = len(indices) - len(todo)
    revision = git_revision()  # read now: a commit made while the run goes is not what its workers run
    environment = current_environment()  # workers are spawned from this interpreter: theirs is the same
    env_id = environment_id(environment)
    jobs = [(i, i - args.first < args.trajectory_pictures) for i in todo]  # (index, draw its picture)

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    records = [r for r in store.load_episodes() if r.get("index") in set(indices)]
    earlier = set(run_environment_ids(records)) - {env_id}
    if jobs and earlier:
        what = ("episodes whose environment was not recorded" if earlier == {"unrecorded"} else
                f"episodes run in another environment ({', '.join(sorted(earlier))}; this one is {env_id})")
        print(f"goalvlm eval: {store.root} holds {what}: runs are deterministic within one environment only, so "
              "this run may be a mix (results.json lists its environments)", file=sys.stderr)
    n_sub = sum(len(r["subtasks"]) for r in records)
    n_succ = sum(int(s["success"]) for r in records for s in r["subtasks"])
    t0 = time.time()
    progress = Progress(
        TextColumn("[bold]eval[/bold]"), BarColumn(), MofNCompleteColumn(), TextColumn("episodes"),
        TextColumn("{task.fields[subtasks]} subtasks  SR {task.fields[sr]}"), TimeElapsedColumn(),
        eta_column(), disable=args.quiet, transient=False,
    )
    with progress:
        task = progress.add_task("eval", total=len(indices), completed=done_before, resumed=done_before,
                                 subtasks=n_sub, sr=f"{n_succ / n_sub:.3f}" if n_sub else "-")
        if jobs:
            run = (ray_results(ray, args.address, args.workers, store, jobs, options, revision) if ray is not None
                   else pool_results(args.workers, store, jobs, options, revision, environment))
            try:
                with run as results:
                    for record in results:
                        records.append(record)
                        n_sub += len(record["subtasks"])
                        n_succ += sum(int(s["success"]) for s in record["subtasks"])
                        progress.update(task, advance=1, subtasks=n_sub, sr=f"{n_succ / max(n_sub, 1):.3f}")
            except KeyboardInterrupt:
                print(f"\ninterrupted; finished episodes are kept in {store.root}, re-run to resume",
                      file=sys.stderr)
                return 130
    from goalvlm.evaluation.report import write_reports

    summary = write_reports(store, options, args=vars(args), revision=run_revision(records),
                            wall_s=time.time() - t0, indices=indices, step_budget=cfg.policy.step_budget)
    m = summary["metrics"]
    print(f"SR {m['SR']:.3f}  SPL {m['SPL']:.3f}  DTG {m['DTG']:.2f} m  "
          f"({m['subtasks']} subtasks, {m['episodes']} episodes) -> {store.root / 'report.md'}")
    return 0


def eta_seconds(task: Any) -> float | None:
    """Seconds left at this invocation's pace: the episodes it finished (not those a resumed folder held)
    over its elapsed time. rich's own estimate keeps only the last 30 s of samples, and an episode takes
    longer than that, so it would never show one."""
    done = task.completed - task.fields.get("resumed", 0)
    if task.total is None or task.elapsed is None or done <= 0:
        return None
    return max(0.0, (task.total - task.completed) * task.elapsed / done)


def eta_column():
    from rich.progress import ProgressColumn
    from rich.text import Text

    class EtaColumn(ProgressColumn):
        def render(self, task: Any) -> Text:
            left = eta_seconds(task)
            shown = "-:--:--" if left is None else str(dt.timedelta(seconds=round(left)))
            return Text(f"ETA {shown}", style="progress.remaining")

    return EtaColumn()


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "compare":
        from goalvlm.evaluation.report import compare_main

        return compare_main(argv[1:])
    if argv and argv[0] == "houses":
        from goalvlm.evaluation.houses import main as houses_main

        return houses_main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return evaluate(args)
    except CliError as exc:
        print(f"goalvlm eval: {exc}", file=sys.stderr)
        return exc.code
    except ValueError as exc:
        print(f"goalvlm eval: {error_text(exc)}", file=sys.stderr)
        return 2
