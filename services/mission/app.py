"""The mission service: hands out the subtask chain, judges STOP against ground truth (simulation),
records per-step and per-subtask metrics and writes the run folder.

The team is whoever joins (the agents' liveliness tokens): before the first episode the mission waits
(``agent_wait_s``) for the sim and at least ``sim.num_agents`` agents, then until no agent has joined for
``team_settle_s``; each episode is played by the agents live at its load, an agent that joins later plays
from the next subtask and one that leaves is no longer waited for (the sim's rules).

For every episode (``GOALVLM_RUNTIME_SPLIT`` / ``EPISODES`` / ``FIRST_INDEX`` / ``SEED`` / ``HOUSE``) it
rebuilds the episode and the navigable grid of its house -- the judge's ground truth, never sent to the
agents -- asks the sim to load it, then per subtask publishes the ``Task`` (also served on the task
queryable for late joiners), asks the sim to play it, and scores the ``subtask_end`` report with
``metrics.score_subtask`` under the in-process runner's rules: the subtask ends at the first STOP or at the
budget; success = the stopper within ``goal.success_radius_m`` of a target instance; SPL with the team's
geodesic start distance; DTG the minimum across agents. The run folder is the evaluator's:
``episodes/*.json``, ``results.json``, ``subtasks.csv``, ``report.md``, ``trajectories/<episode>.png`` and
``steps/<episode>.jsonl`` (one line per lockstep step: poses, live agents, missing commands), plus every
agent's own path: ``agents`` in ``results.json``, the ``agent_ids`` and ``agent_paths`` columns of
``subtasks.csv``.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from goalvlm.bus import AliveChange, Node, key_events, key_fused_map, key_sim_control, key_sim_report, key_task
from goalvlm.config import GoalVLMConfig
from goalvlm.evaluation.runner import EpisodeTrace, _json_safe
from goalvlm.evaluation.store import RunStore, atomic_write_json
from goalvlm.messages import Event, FusedMap, SimControl, SimReport, Task
from goalvlm.metrics import BUDGET_EXHAUSTED, STOP_CALLED, EpisodeResult, score_subtask
from goalvlm.runtime.episodes import load_episode
from goalvlm.runtime.settings import RuntimeSettings

from services.common.bus_service import configure_logging, mark_ready, open_node, serve_diag, stop_on_signals

log = logging.getLogger("goalvlm.mission")


class MissionError(RuntimeError):
    pass


class Mission:
    def __init__(self, cfg: GoalVLMConfig, rt: RuntimeSettings, node: Node):
        self.cfg, self.rt, self.node = cfg, rt, node
        self.num_agents = int(cfg.sim.num_agents)
        self.cond = threading.Condition()
        self.reports: list[SimReport] = []
        self.live: dict[str, set[str]] = {}
        self.task: Task | None = None
        self.request_id = 0
        self.status_line: dict[str, Any] = {"state": "starting"}

    def start(self) -> None:
        n = self.node
        n.subscribe(key_sim_report(n.mission), SimReport, self._on_report)
        n.watch_alive(self._on_alive)
        n.serve(key_task(n.mission), lambda _p: self.task)
        serve_diag(n, "mission", 0, lambda: dict(self.status_line))
        n.declare_alive("mission", 0)

    def _on_report(self, msg: SimReport, key: str) -> None:
        with self.cond:
            self.reports.append(msg)
            self.cond.notify_all()

    def _on_alive(self, change: AliveChange) -> None:
        with self.cond:
            nodes = self.live.setdefault(change.service, set())
            (nodes.add if change.alive else nodes.discard)(change.node_id)
            self.cond.notify_all()

    def _event(self, kind: str, **payload: Any) -> None:
        self.node.publish(key_events(self.node.mission), Event(kind=kind, source="mission/0",
                                                               payload=_json_safe(payload)))

    # ------------------------------------------------------------------ talking to the sim
    def _agents(self) -> list[int]:
        return sorted(int(a) for a in self.live.get("agent", set()) if a.isdigit())

    def _wait_for_station(self, stop: threading.Event) -> list[int]:
        now = time.monotonic()
        deadline = now + self.rt.agent_wait_s
        with self.cond:
            seen, changed = self._agents(), now
            while not stop.is_set() and time.monotonic() < deadline:
                agents = self._agents()
                if agents != seen:
                    seen, changed = agents, time.monotonic()
                if (self.live.get("sim") and len(agents) >= self.num_agents
                        and time.monotonic() - changed >= self.rt.team_settle_s):
                    break
                self.cond.wait(timeout=0.1)
            agents = self._agents()
            if not self.live.get("sim"):
                raise MissionError(f"no sim service on mission {self.node.mission!r} after {self.rt.agent_wait_s} s")
        if len(agents) < self.num_agents:
            log.warning("only agents %s of %d are up; going on with them", agents, self.num_agents)
        if not agents:
            raise MissionError("no agent is up")
        return agents

    def _ask(self, ctl_fields: dict[str, Any], until: set[str], timeout_s: float, stop: threading.Event,
             on_step: Any = None) -> SimReport:
        with self.cond:
            self.request_id += 1
            rid = self.request_id
        ctl = SimControl(request_id=rid, **ctl_fields)
        # a request sent before this session knows the sim's subscription may go nowhere (a client's publisher
        # sends only to known subscribers); once known, this returns at once
        self.node.wait_for_subscribers(key_sim_control(self.node.mission), timeout_s=10.0)
        self.node.publish(key_sim_control(self.node.mission), ctl)
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not stop.is_set():
                while self.reports:
                    r = self.reports.pop(0)
                    if r.request_id != rid:
                        continue
                    if r.status == "error":
                        raise MissionError(f"sim: {r.error}")
                    if r.status in until:
                        return r
                    if on_step is not None:
                        on_step(r)
                if time.monotonic() >= deadline:
                    break
                if not self.live.get("sim"):
                    raise MissionError("the sim service left")
                self.cond.wait(timeout=0.2)
        if not stop.is_set():  # tell the sim to give up on this request
            self.node.publish(key_sim_control(self.node.mission), SimControl(request_id=rid, op="halt"))
        raise MissionError(f"no {sorted(until)} report for sim request {ctl.op} within {timeout_s:.0f} s")

    # ------------------------------------------------------------------ episodes
    def run_episode(self, index: int, store: RunStore, stop: threading.Event) -> dict[str, Any]:
        from goalvlm.sim.navigation import NavigationGrid
        from goalvlm.sim.world import AGENT_HEIGHT_M

        rt, cfg = self.rt, self.cfg
        t0 = time.perf_counter()
        with self.cond:
            n = max(1, len(self._agents()))  # the sim places every agent live at the load, at least these
        # the tasks do not depend on the team size (runtime.episodes): the sim's team may differ from n
        loaded = load_episode(rt.split, index, n, rt.seed, rt.house)
        ep, scene = loaded.episode, loaded.scene
        episode_id = loaded.episode_id
        nav = NavigationGrid(scene, resolution=cfg.mapping.resolution_m, agent_radius=cfg.planning.agent_radius_m,
                             agent_height=AGENT_HEIGHT_M)
        loaded_report = self._ask({"op": "load", "split": rt.split, "episode_index": index, "seed": rt.seed,
                                   "num_agents": n, "house": rt.house}, {"loaded"}, 120.0, stop)
        poses = {int(k): v for k, v in loaded_report.poses.items()}
        tasks = ep.tasks[: rt.max_subtasks] if rt.max_subtasks else list(ep.tasks)
        budget = int(cfg.policy.step_budget)
        radius = float(cfg.goal.success_radius_m)
        paths = {a: [(p[0], p[1])] for a, p in sorted(poses.items())}  # agent -> its (x, y), step by step
        trace = EpisodeTrace(navigable=nav.navigable, nav_frame=nav.frame)
        for task in tasks:
            boxes = [[float(i.bbox_min[0]), float(i.bbox_min[1]), float(i.bbox_max[0]), float(i.bbox_max[1])]
                     for i in (scene.instances.get(iid) for iid in task.instance_ids) if i is not None]
            trace.targets.append({"goal": task.goal_text, "boxes": boxes})
        steps_dir = store.root / "steps"
        steps_dir.mkdir(parents=True, exist_ok=True)
        step_log = (steps_dir / f"{store.episode_path(episode_id).stem}.jsonl").open("w")
        self._event("episode_start", episode_id=episode_id, index=index, subtasks=len(tasks), agents=len(poses))
        subtasks, agent_steps, missing = [], 0, 0
        try:
            for k, task in enumerate(tasks):
                ids = list(task.instance_ids)
                self.task = Task(episode_id=episode_id, index=k, num_subtasks=len(tasks), goal_text=task.goal_text,
                                 kind=task.kind, category=task.category, step_budget=budget)
                self.node.publish(key_task(self.node.mission), self.task)
                self.status_line = {"state": "running", "episode_id": episode_id, "subtask": k}
                self._event("subtask_start", episode_id=episode_id, subtask=k, goal=task.goal_text)

                started: dict[int, Any] = {}

                def on_step(r: SimReport, k: int = k, started: dict[int, Any] = started) -> None:
                    if r.status == "started":  # the subtask's team is placed: joiners have their bodies
                        started.update({int(a): p for a, p in r.poses.items()})
                        return
                    step_log.write(json.dumps({"subtask": k, "step": r.step, "seq": r.seq, "poses": r.poses,
                                               "live": r.live_agents, "missing": r.missing_commands}) + "\n")

                timeout = budget * (rt.step_timeout_s + 2.0) + rt.barrier_timeout_s + 30.0
                end = self._ask({"op": "run", "episode_id": episode_id, "subtask_index": k, "step_budget": budget},
                                {"subtask_end"}, timeout, stop, on_step)
                poses = {int(a): p for a, p in end.poses.items()}
                positions = np.asarray(end.trajectory, dtype=np.float64)
                columns = sorted(poses)[: positions.shape[1]]  # the trajectory's agents, in id order
                for i, a in enumerate(columns):
                    paths.setdefault(a, [tuple(positions[0, i])]).extend(map(tuple, positions[1:, i]))
                if not started:
                    started = {a: tuple(positions[0, i]) for i, a in enumerate(columns)}
                geodesic_start = min(nav.geodesic_distance(p[:2], ids, radius) for p in started.values())
                agent_steps += (positions.shape[0] - 1 + (end.stop_agent is not None)) * max(1, len(end.live_agents))
                missing += end.missing_commands
                success, matched = False, None
                if end.stop_agent is not None:
                    x, y, _ = poses[end.stop_agent]
                    distances = {t: nav.distance_to_instances(x, y, [t]) for t in ids}
                    matched = min(distances, key=distances.get)
                    success = bool(distances[matched] <= radius)
                    matched = matched if success else None
                    trace.stops.append({"x": x, "y": y, "subtask": k, "success": success})
                per_agent_dtg = [nav.geodesic_distance(poses[a][:2], ids, radius) for a in sorted(poses)]
                result = score_subtask(
                    episode_id=episode_id, position=k, category=task.category, kind=task.kind, success=success,
                    geodesic_start=geodesic_start, positions=positions, per_agent_dtg=per_agent_dtg,
                    stop_reason=STOP_CALLED if end.stop_agent is not None else BUDGET_EXHAUSTED,
                    goal_text=task.goal_text, matched_instance=matched, step_budget=budget,
                    extra={"stop_agent": end.stop_agent, "live_agents": end.live_agents, "agent_ids": columns,
                           # the STOP is the step after the trajectory's last move
                           "stop_step": positions.shape[0] if end.stop_agent is not None else None,
                           "missing_commands": end.missing_commands, "halted": end.halted},
                )
                subtasks.append(result)
                self._event("subtask_success" if success else "subtask_failure", episode_id=episode_id, subtask=k,
                            goal=task.goal_text, spl=result.spl, dtg=result.dtg, steps=result.steps,
                            stop_agent=end.stop_agent)
        finally:
            step_log.close()
        fused = self.node.get_one(key_fused_map(self.node.mission), FusedMap, timeout_s=2.0)
        if fused is not None and fused.channels.shape[1:] == (cfg.mapping.map_size_cells,) * 2:
            from goalvlm.geometry import MapFrame

            trace.fused = fused.channels.astype(np.float32)
            trace.frame = MapFrame.from_config(cfg.mapping)
        trace.trajectories = [paths[a] for a in sorted(paths)]
        episode_result = EpisodeResult(episode_id=episode_id, subtasks=subtasks, scene=json.dumps(ep.scene),
                                       num_agents=len(paths), seed=ep.seed)
        record = episode_result.to_dict()
        record.update({"index": index, "agents": sorted(paths), "wall_s": time.perf_counter() - t0,
                       "agent_steps": agent_steps,
                       "missing_commands": missing, "runtime": "distributed"})
        if self.rt.pictures:
            from goalvlm.evaluation.pictures import draw_episode

            rel = Path("trajectories") / f"{store.episode_path(episode_id).stem}.png"
            draw_episode(store.root / rel, ep, trace, episode_result)
            record["trajectory_picture"] = str(rel)
        record = _json_safe(record)
        store.write_episode(episode_id, record)
        self._event("episode_end", episode_id=episode_id, index=index,
                    success=[s.success for s in subtasks], spl=[s.spl for s in subtasks])
        return record

    def run(self, stop: threading.Event) -> int:
        from goalvlm.evaluation.report import write_reports

        rt = self.rt
        t0 = time.perf_counter()
        try:
            agents = self._wait_for_station(stop)
        except MissionError as exc:
            log.error("%s", exc)
            self._event("fault", error=str(exc))
            return 1
        log.info("station up: agents %s", agents)
        store = RunStore(rt.out)
        options = {"split": rt.split, "agents": self.num_agents, "seed": rt.seed, "policy": self.cfg.policy.name,
                   "reasoning": self.cfg.policy.use_reasoning, "memory": self.cfg.policy.use_memory,
                   "allocation": self.cfg.coordination.allocation, "detector": self.cfg.detector.backend,
                   "reasoner": self.cfg.reasoner.backend, "step_budget": self.cfg.policy.step_budget,
                   "house": rt.house, "max_subtasks": rt.max_subtasks, "runtime": "distributed"}
        indices = list(range(rt.first_index, rt.first_index + rt.episodes))
        records = []
        try:
            for index in indices:
                if stop.is_set():
                    return 130
                records.append(self.run_episode(index, store, stop))
        except MissionError as exc:
            log.error("mission aborted: %s", exc)
            self._event("fault", error=str(exc))
            return 1
        options["agents"] = max(r["num_agents"] for r in records)  # the largest team that played
        summary = write_reports(store, options, {"runtime": rt.model_dump()}, wall_s=time.perf_counter() - t0,
                                indices=indices)
        write_agent_paths(store.root, records)
        atomic_write_json(store.root / "bus_drops.json", self.node.drops.stats())
        metrics = summary["metrics"]
        self.status_line = {"state": "done", **metrics}
        self._event("info", run_complete=True, out=str(store.root), **{k: v for k, v in metrics.items()
                                                                       if not (isinstance(v, float) and math.isnan(v))})
        log.info("run complete: SR %.3f SPL %.3f DTG %s -> %s", metrics["SR"], metrics["SPL"], metrics["DTG"],
                 store.root)
        return 0


def write_agent_paths(root: Path, records: list[dict[str, Any]]) -> None:
    """Every agent's own path beside the evaluator's tables (whose path length is the team's):
    ``results.json`` gains ``agents`` (each agent's path in metres, in all and per subtask) and
    ``subtasks.csv`` the columns ``agent_ids`` and ``agent_paths`` (JSON lists, in the same order)."""
    by_subtask: dict[tuple[str, int], tuple[list[int], list[float]]] = {}
    total: dict[int, float] = {}
    for r in records:
        for s in r["subtasks"]:
            paths = [float(p) for p in s.get("agent_paths") or []]
            ids = [int(a) for a in s.get("extra", {}).get("agent_ids") or range(len(paths))]
            by_subtask[(s["episode_id"], int(s["position"]))] = (ids, paths)
            for a, p in zip(ids, paths, strict=False):
                total[a] = total.get(a, 0.0) + p
    results_path = root / "results.json"
    summary = json.loads(results_path.read_text())
    summary["agents"] = {
        "ids": sorted(total), "path_m": {str(a): total[a] for a in sorted(total)},
        "subtasks": [{"episode_id": e, "position": pos, "path_m": dict(zip(map(str, ids), paths, strict=False))}
                     for (e, pos), (ids, paths) in by_subtask.items()],
    }
    atomic_write_json(results_path, summary)
    csv_path = root / "subtasks.csv"
    with csv_path.open(newline="") as f:
        reader = csv.DictReader(f)
        columns = [c for c in reader.fieldnames or [] if c not in ("agent_ids", "agent_paths")]
        rows = list(reader)
    for row in rows:
        ids, paths = by_subtask.get((row["episode_id"], int(row["position"])), ([], []))
        row["agent_ids"], row["agent_paths"] = json.dumps(ids), json.dumps(paths)
    tmp = csv_path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns + ["agent_ids", "agent_paths"])
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(csv_path)


def run(cfg: GoalVLMConfig, host: str | None = None, port: int | None = None, log_level: str = "info") -> int:
    configure_logging(log_level, "mission")
    rt = RuntimeSettings()
    stop = stop_on_signals()
    node = open_node(cfg, "mission", 0)
    try:
        mission = Mission(cfg, rt, node)
        mission.start()
        mark_ready(rt)
        return mission.run(stop)
    finally:
        time.sleep(0.2)  # let the last events leave before the session closes
        node.close()
