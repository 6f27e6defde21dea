"""``goalvlm run``: the whole ground station as local processes on loopback, one command.

Starts the detector and reasoner servers (HTTP on free 127.0.0.1 ports), the fusion broker, the sim, N
agents and the mission (Zenoh peers, multicast scouting off: every service connects to the launcher's own
listening peer on a free 127.0.0.1 port and gossip links them directly), shows progress from the events
and sim reports, prints SR / SPL / DTG, and leaves the run folder of the mission
(``--out``: metrics JSON, per-subtask CSV, a picture per episode).

Every child runs in its own process group and is asked to die with the launcher (``PR_SET_PDEATHSIG``);
on completion, on Ctrl-C or when a service the run needs dies, every group gets SIGTERM, then SIGKILL
after a grace period: no orphans. Logs of the children go to ``<out>/logs/<service>.log``.

``LocalStation`` is the same machinery as a library, for tests and benchmarks (start, kill and restart
single services).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args

REPO_ROOT = Path(__file__).resolve().parents[2]
PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def free_port(host: str = "127.0.0.1") -> int:
    import socket

    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@dataclass
class Service:
    name: str  # e.g. "agent-1"
    kind: str  # detector | reasoner | fusion | sim | mission | agent
    popen: subprocess.Popen
    log_path: Path
    ready_file: Path | None = None
    url: str | None = None
    env: dict[str, str] = field(default_factory=dict)  # what it was started with beside the station's

    @property
    def alive(self) -> bool:
        return self.popen.poll() is None

    def log_tail(self, lines: int = 30) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


@dataclass
class LocalStation:
    """A set of service processes sharing one mission on loopback."""

    mission: str
    log_dir: Path
    env: dict[str, str] = field(default_factory=dict)  # GOALVLM_* settings for every child
    python: str = sys.executable
    config_file: str | None = None
    log_level: str = "info"

    def __post_init__(self) -> None:
        from goalvlm.bus import Node, free_tcp_endpoint

        self.log_dir = Path(self.log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.endpoint = free_tcp_endpoint()
        self.hub = Node.open(self.mission, "launcher", 0, listen=[self.endpoint])
        self.services: dict[str, Service] = {}
        self._counter = 0
        self.detector_port = free_port()
        self.reasoner_port = free_port()

    def child_env(self, extra: dict[str, str] | None = None) -> dict[str, str]:
        env = dict(os.environ)  # the user's GOALVLM_* settings reach every service
        # the first request to a server pays for its warm-up (text embeddings of the prompts): do not count
        # that as an outage, it would make the first step depend on timing
        env.setdefault("GOALVLM_DETECTOR__TIMEOUT_S", "20")
        env.setdefault("GOALVLM_REASONER__TIMEOUT_S", "20")
        env.update({
            "GOALVLM_BUS__MISSION": self.mission, "GOALVLM_BUS__MODE": "peer",
            "GOALVLM_BUS__CONNECT": json.dumps([self.endpoint]), "GOALVLM_BUS__LISTEN": "[]",
            "GOALVLM_DETECTOR__PORT": str(self.detector_port), "GOALVLM_REASONER__PORT": str(self.reasoner_port),
            "GOALVLM_DETECTOR__URL": f"http://127.0.0.1:{self.detector_port}",
            "GOALVLM_REASONER__URL": f"http://127.0.0.1:{self.reasoner_port}",
            "GOALVLM_DETECTOR__HOST": "127.0.0.1", "GOALVLM_REASONER__HOST": "127.0.0.1",
            "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false",
            "PYTHONUNBUFFERED": "1",
        })
        env.update(self.env)
        env.update(extra or {})
        return env

    def start(self, kind: str, name: str | None = None, env: dict[str, str] | None = None) -> Service:
        name = name or kind
        if name in self.services and self.services[name].alive:
            raise RuntimeError(f"{name} is already running")
        self._counter += 1
        ready = self.log_dir / f".ready-{name}-{self._counter}"
        extra = dict(env or {})
        if kind not in ("detector", "reasoner"):
            extra["GOALVLM_RUNTIME_READY_FILE"] = str(ready)
        cmd = [self.python, "-m", "goalvlm.cli", "serve", kind, "--log-level", self.log_level]
        if self.config_file:
            cmd += ["--config", self.config_file]
        log_path = self.log_dir / f"{name}.log"
        with log_path.open("ab") as log:
            popen = subprocess.Popen(cmd, cwd=REPO_ROOT, env=self.child_env(extra), stdout=log,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                                     preexec_fn=_die_with_parent)
        url = None
        if kind == "detector":
            url = f"http://127.0.0.1:{self.detector_port}"
        elif kind == "reasoner":
            url = f"http://127.0.0.1:{self.reasoner_port}"
        svc = Service(name, kind, popen, log_path, None if url else ready, url, dict(env or {}))
        self.services[name] = svc
        return svc

    def restart(self, name: str) -> Service:
        """Start a service that exited again, as it was started (its log goes on)."""
        svc = self.services[name]
        return self.start(svc.kind, name, svc.env)

    def wait_ready(self, svc: Service, timeout_s: float = 120.0) -> None:
        import httpx

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not svc.alive:
                raise RuntimeError(f"{svc.name} exited with {svc.popen.returncode}:\n{svc.log_tail()}")
            if svc.url is not None:
                with contextlib.suppress(httpx.HTTPError):
                    if httpx.get(svc.url + "/ready", timeout=1.0, trust_env=False).status_code == 200:
                        return
            elif svc.ready_file is not None and svc.ready_file.exists():
                return
            time.sleep(0.05)
        raise TimeoutError(f"{svc.name} not ready after {timeout_s} s:\n{svc.log_tail()}")

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        svc = self.services[name]
        with contextlib.suppress(ProcessLookupError):
            os.killpg(svc.popen.pid, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            svc.popen.wait(timeout=10)

    def stop(self, name: str, grace_s: float = 5.0) -> int | None:
        svc = self.services[name]
        if svc.alive:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(svc.popen.pid, signal.SIGTERM)
            try:
                svc.popen.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(svc.popen.pid, signal.SIGKILL)
                svc.popen.wait(timeout=10)
        # anything left in the group (a child of the service) goes too
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(svc.popen.pid, signal.SIGKILL)
        return svc.popen.returncode

    def close(self, grace_s: float = 5.0) -> None:
        for name in reversed(list(self.services)):
            self.stop(name, grace_s)
        self.hub.close()

    def __enter__(self) -> LocalStation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Supervisor:
    """Restarts a service that died, up to ``max_restarts`` times each, after a backoff that doubles from
    ``backoff_s`` (a service that dies at once again does not spin): the agents ride out a model server or
    the broker being away (they degrade and say so), and a restarted agent rejoins the team. The simulator
    holds the world of the episode, so losing it ends the run, as losing the mission does. Every exit and
    restart is also an Event on the mission's ``events`` key, for the console and the recordings."""

    FATAL = ("sim",)
    MAX_BACKOFF_S = 8.0

    def __init__(self, station: LocalStation, max_restarts: int = 5, stream: Any = sys.stderr,
                 backoff_s: float = 0.25) -> None:
        self.station, self.max_restarts, self.stream, self.backoff_s = station, max_restarts, stream, backoff_s
        self.restarts: dict[str, int] = {}
        self._due: dict[str, float] = {}  # service -> monotonic time of its restart

    def _event(self, kind: str, payload: dict[str, Any]) -> None:
        from goalvlm.bus import key_events
        from goalvlm.messages import Event

        try:
            self.station.hub.publish(key_events(self.station.mission), Event(kind=kind, source="launcher/0",
                                                                               payload=payload))
        except Exception as exc:  # the report must never be what stops the supervision
            print(f"goalvlm run: could not publish a supervision event: {exc}", file=self.stream, flush=True)

    def check(self) -> str | None:
        """Restart what died (when its backoff is over); the reason the run cannot go on, if any."""
        now = time.monotonic()
        for name, svc in list(self.station.services.items()):
            if svc.alive or svc.kind == "mission":
                continue
            code = svc.popen.returncode
            if name not in self._due:
                self._event("fault", {"fault": "service_exit", "service": name, "exit_code": code})
                if svc.kind in self.FATAL:
                    return f"{name} died ({code}):\n{svc.log_tail()}"
                if self.restarts.get(name, 0) >= self.max_restarts:
                    return f"{name} died {self.max_restarts + 1} times, the last ({code}):\n{svc.log_tail()}"
                self.restarts[name] = self.restarts.get(name, 0) + 1
                delay = min(self.MAX_BACKOFF_S, self.backoff_s * 2 ** (self.restarts[name] - 1))
                self._due[name] = now + delay
                print(f"goalvlm run: {name} exited ({code}): restarting in {delay:.2f} s "
                      f"({self.restarts[name]}/{self.max_restarts})", file=self.stream, flush=True)
            if now >= self._due[name]:
                del self._due[name]
                self.station.restart(name)
                self._event("info", {"info": "service_restarted", "service": name,
                                     "restart": self.restarts[name], "of": self.max_restarts})
        return None


class Progress:
    """One line per subtask (and a step counter) from the mission's events and the sim's reports."""

    def __init__(self, station: LocalStation, stream: Any = sys.stdout):
        from goalvlm.bus import key_events, key_sim_report
        from goalvlm.messages import Event, SimReport

        self.stream = stream
        self.last_step_print = 0.0
        self.done = threading.Event()
        self.final: dict[str, Any] = {}
        station.hub.subscribe(key_events(station.mission), Event, self._on_event)
        station.hub.subscribe(key_sim_report(station.mission), SimReport, self._on_report)

    def _print(self, text: str) -> None:
        print(text, file=self.stream, flush=True)

    def _on_event(self, ev: Any, key: str) -> None:
        p = ev.payload
        if ev.kind == "episode_start":
            self._print(f"episode {p.get('episode_id')}: {p.get('subtasks')} subtasks, {p.get('agents')} agents")
        elif ev.kind == "subtask_start":
            self._print(f"  subtask {int(p.get('subtask', 0)) + 1}: find '{p.get('goal')}'")
        elif ev.kind in ("subtask_success", "subtask_failure"):
            ok = "success" if ev.kind == "subtask_success" else "failure"
            dtg = p.get("dtg")
            self._print(f"    -> {ok} after {p.get('steps')} steps (SPL {float(p.get('spl') or 0):.2f}, "
                        f"DTG {'n/a' if dtg is None else f'{float(dtg):.2f} m'})")
        elif ev.kind in ("degraded", "recovered", "fault"):
            self._print(f"    [{ev.source}] {ev.kind}: {p}")
        elif ev.kind == "info" and p.get("run_complete"):
            self.final = dict(p)
            self.done.set()

    def _on_report(self, r: Any, key: str) -> None:
        now = time.monotonic()
        if r.status == "step" and now - self.last_step_print > 5.0:
            self.last_step_print = now
            self._print(f"    step {r.step} (agents live: {r.live_agents})")


def build_parser() -> argparse.ArgumentParser:
    from goalvlm.cli_args import SPLITS, ArgumentParser, int_range, mission_name, positive_seconds
    from goalvlm.config import PolicyName
    from goalvlm.runtime.episodes import HOUSES, WORLD_HOUSES

    p = ArgumentParser(prog="goalvlm run", description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", type=int_range(1, 64), default=2, help="agent processes in the team")
    p.add_argument("--episodes", type=int_range(1, 100_000), default=1, help="episodes to play, one after another")
    p.add_argument("--first-index", type=int_range(0), default=0, help="index of the first episode of the split")
    p.add_argument("--split", default="val", choices=SPLITS, help="episode split")
    p.add_argument("--seed", type=int_range(0), default=None, help="episode sampling seed (default: the split's)")
    p.add_argument("--house", default="default", choices=[*HOUSES, *WORLD_HOUSES],
                   help="house size (small: short test runs; large: the world of goalvlm eval --world large)")
    p.add_argument("--step-budget", type=int_range(1, 100_000), default=None,
                   help="steps per subtask (default: the config's policy.step_budget, 500)")
    p.add_argument("--max-subtasks", type=int_range(1), default=None,
                   help="play only the first K subtasks of each episode (default: every subtask)")
    p.add_argument("--policy", default=None, choices=get_args(PolicyName),
                   help="navigation policy (default: the config's policy.name, goalvlm)")
    p.add_argument("--no-memory", action="store_true", help="agents without the object memory (faster start)")
    p.add_argument("--out", default=None, help="run folder (default: runs/run-<time>)")
    p.add_argument("--overwrite", action="store_true", help="replace the run in --out instead of refusing")
    p.add_argument("--config", default=None, help="YAML config for every service (default: the built-in settings)")
    p.add_argument("--mission", type=mission_name, default=None,
                   help="Zenoh mission name (default: unique per run)")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"],
                   help="log level of every service")
    p.add_argument("--timeout", type=positive_seconds, default=None,
                   help="abort the run after this many seconds (default: no limit)")
    return p


def station_env(args: argparse.Namespace, out: Path) -> dict[str, str]:
    env = {"GOALVLM_SIM__NUM_AGENTS": str(args.agents), "GOALVLM_RUNTIME_EPISODES": str(args.episodes),
           "GOALVLM_RUNTIME_FIRST_INDEX": str(args.first_index), "GOALVLM_RUNTIME_SPLIT": args.split,
           "GOALVLM_RUNTIME_HOUSE": args.house, "GOALVLM_RUNTIME_OUT": str(out)}
    if args.seed is not None:
        env["GOALVLM_RUNTIME_SEED"] = str(args.seed)
    if args.step_budget is not None:
        env["GOALVLM_POLICY__STEP_BUDGET"] = str(args.step_budget)
    if args.max_subtasks is not None:
        env["GOALVLM_RUNTIME_MAX_SUBTASKS"] = str(args.max_subtasks)
    if args.policy:
        env["GOALVLM_POLICY__NAME"] = args.policy
    if args.no_memory:
        env["GOALVLM_POLICY__USE_MEMORY"] = "false"
    return env


def start_station(station: LocalStation, num_agents: int, timeout_s: float = 180.0) -> None:
    """Model servers, fusion, sim, agents, in dependency order; each waited for."""
    servers = [station.start("detector"), station.start("reasoner")]
    bus = [station.start("fusion"), station.start("sim")]
    agents = [station.start("agent", f"agent-{i}", {"GOALVLM_RUNTIME_AGENT_ID": str(i)}) for i in range(num_agents)]
    for svc in servers + bus + agents:
        station.wait_ready(svc, timeout_s)


def check_start(args: argparse.Namespace, out: Path) -> None:
    """Everything a run needs from its command line, checked before any process starts or any file is
    written: every child reads the file and the environment, and the mission overwrites what --out holds."""
    from goalvlm.cli_args import CliError, check_episode_range, check_out_dir, create_out_dir, error_text, load_config
    from goalvlm.evaluation.store import RUN_ARTEFACTS, RunStore
    from goalvlm.runtime.settings import check_runtime_environment

    load_config(args.config)
    try:
        check_runtime_environment()
    except ValueError as exc:
        raise CliError(f"bad config: {error_text(exc)}") from None
    check_episode_range(args.split, args.first_index, args.episodes, "--first-index")
    try:  # a run that never finished an episode (its services failed to start): its folder is taken over
        failed_start = (out.is_dir() and not RunStore(out).has_episodes()
                        and all(entry.name in RUN_ARTEFACTS for entry in out.iterdir()))
    except OSError:
        failed_start = False
    check_out_dir(out, overwrite=args.overwrite, reusable=failed_start)
    create_out_dir(out, RUN_ARTEFACTS if args.overwrite or failed_start else ())


def main(argv: list[str] | None = None) -> int:
    from goalvlm.cli_args import CliError
    from goalvlm.evaluation.environment import git_revision

    args = build_parser().parse_args(argv)
    out = Path(args.out or f"runs/run-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    try:
        check_start(args, out)
    except CliError as exc:
        print(f"goalvlm run: {exc}", file=sys.stderr)
        return exc.code
    revision = git_revision()  # read now: a commit made while the run goes is not what its services run
    mission = args.mission or f"run{os.getpid()}"

    def on_term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    station = LocalStation(mission, out / "logs", station_env(args, out),
                           config_file=args.config, log_level=args.log_level)
    rc = 1
    try:
        progress = Progress(station)
        print(f"goalvlm run: starting {args.agents} agents + detector, reasoner, fusion, sim, mission "
              f"(mission {mission!r}, logs in {out / 'logs'})", flush=True)
        start_station(station, args.agents)
        mission_svc = station.start("mission")
        deadline = None if args.timeout is None else time.monotonic() + args.timeout
        supervisor = Supervisor(station)
        while mission_svc.alive:
            fatal = supervisor.check()
            if fatal is not None:
                print(f"goalvlm run: {fatal}", file=sys.stderr)
                return 1
            if deadline is not None and time.monotonic() > deadline:
                print(f"goalvlm run: timed out after {args.timeout} s", file=sys.stderr)
                return 1
            time.sleep(0.2)
        rc = mission_svc.popen.returncode
        if rc != 0:
            print(f"goalvlm run: the mission failed ({rc}):\n{mission_svc.log_tail()}", file=sys.stderr)
            return rc
        from goalvlm.evaluation.report import stamp_revision
        from goalvlm.evaluation.store import RunStore

        stamp_revision(RunStore(out), revision)
        results = json.loads((out / "results.json").read_text())
        m = results["metrics"]
        dtg = "n/a" if m["DTG"] is None else f"{m['DTG']:.2f} m"
        print(f"SR {m['SR']:.3f}  SPL {m['SPL']:.3f}  DTG {dtg}  ({m['subtasks']} subtasks, {m['episodes']} "
              f"episodes) -> {out}", flush=True)
        del progress
        return 0
    except KeyboardInterrupt:
        print("goalvlm run: interrupted, shutting down", file=sys.stderr, flush=True)
        rc = 130
        return rc
    except (RuntimeError, TimeoutError) as exc:
        print(f"goalvlm run: {exc}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        with contextlib.suppress(KeyboardInterrupt):
            station.close()


if __name__ == "__main__":
    raise SystemExit(main())
