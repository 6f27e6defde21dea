"""goalvlm eval on Ray, real Ray on 127.0.0.1: a folder started by one executor is finished by the other with
the same records, pictures and subtask table as a plain local run; bad addresses are refused in one line."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from _serving import free_port
from goalvlm.evaluation.cli import main as eval_main
from goalvlm.evaluation.cluster import parse_address
from goalvlm.evaluation.environment import current_environment, environment_id

pytest.importorskip("ray", reason="the cluster extra (ray) is not installed")

pytestmark = pytest.mark.timeout(600)

TINY = [
    "--split",
    "val",
    "--agents",
    "1",
    "--workers",
    "2",
    "--max-subtasks",
    "1",
    "--step-budget",
    "8",
    "--trajectory-pictures",
    "3",
    "--quiet",
]
# Ray keeps to loopback (its own default is the host's network address) and to a token of the test's own
RAY_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_AUTH_MODE": "token", "RAY_USAGE_STATS_ENABLED": "0"}


@pytest.fixture(scope="module")
def ray_env():
    return {**os.environ, **RAY_ENV, "RAY_AUTH_TOKEN": uuid.uuid4().hex}


@pytest.fixture(scope="module")
def ray_head(ray_env):
    """A Ray head of two CPUs, as `ray start` makes one on a cluster's first node; its address."""
    port = free_port()
    ray_cli = Path(sys.executable).with_name("ray")
    head = subprocess.Popen(
        [
            str(ray_cli),
            "start",
            "--head",
            "--block",
            "--port",
            str(port),
            "--num-cpus",
            "2",
            "--node-ip-address",
            "127.0.0.1",
            "--disable-usage-stats",
            "--include-dashboard=false",
            "--dashboard-agent-listen-port",  # its fixed default would meet another Ray on this machine
            str(free_port()),
            "--object-store-memory",
            str(128 * 1024**2),
        ],
        env=ray_env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 90
        while not _answers(port):
            assert head.poll() is None, head.stderr.read()[-2000:]
            assert time.monotonic() < deadline, "the Ray head did not start in 90 s"
            time.sleep(0.2)
        yield f"127.0.0.1:{port}"
    finally:
        head.send_signal(signal.SIGTERM)  # --block: the head stops its own processes on SIGTERM
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            head.kill()
            head.wait()


def _answers(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def _eval_process(args: list[str], env: dict[str, str], timeout_s: float = 400) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "goalvlm.cli", "eval", *args], env=env, capture_output=True, text=True, timeout=timeout_s
    )


def _interruptible() -> None:
    # a shell's background job ignores SIGINT, and the run would inherit that: Ctrl-C must reach it
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _records(out: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((out / "episodes").glob("*.json"))}


def _pictures(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out / "trajectories").glob("*.png"))}


def _same_as_plain(out: Path, plain: Path, episodes: int, pictures: int) -> None:
    """``out``'s episodes, pictures and subtask table are those of the plain local run in ``plain``, and each
    episode carries the environment of the worker that ran it (this machine's)."""
    expected, records = _records(plain), _records(out)
    assert len(expected) == episodes and sorted(records) == sorted(expected)
    here = environment_id(current_environment())
    for name, record in records.items():
        assert record["subtasks"] == expected[name]["subtasks"], (out.name, name)
        assert record["environment_id"] == here and record["environment"]["packages"]
    assert _pictures(out) == _pictures(plain) and len(_pictures(out)) == pictures
    assert (out / "subtasks.csv").read_text() == (plain / "subtasks.csv").read_text()
    assert json.loads((out / "results.json").read_text())["environments"] == {here: episodes}
    assert (out / "run_config.json").read_text() == (plain / "run_config.json").read_text()


def test_a_folder_started_on_a_ray_cluster_is_finished_locally_as_a_local_run(tmp_path, ray_head, ray_env):
    plain, started, config = tmp_path / "plain", tmp_path / "started", tmp_path / "short.yaml"
    config.write_text("policy:\n  step_budget: 6\n")  # sent to the tasks with them: a node need not hold it
    cut = TINY.index("--step-budget")
    one = [*TINY[:cut], *TINY[cut + 2 :], "--workers", "1", "--config", str(config)]
    assert eval_main([*one, "--episodes", "2", "--out", str(plain)]) == 0
    done = _eval_process(
        [*one, "--episodes", "1", "--out", str(started), "--executor", "ray", "--address", ray_head], ray_env
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert eval_main([*one, "--episodes", "2", "--out", str(started)]) == 0
    _same_as_plain(started, plain, episodes=2, pictures=2)
    assert all(s["steps"] <= 6 for r in _records(started).values() for s in r["subtasks"])


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_folder_started_by_one_executor_is_finished_by_the_other_as_a_local_run(tmp_path, ray_head, ray_env):
    plain, local_first, ray_first = tmp_path / "plain", tmp_path / "local-first", tmp_path / "ray-first"
    assert eval_main([*TINY, "--episodes", "4", "--out", str(plain)]) == 0

    assert eval_main([*TINY, "--episodes", "2", "--out", str(local_first)]) == 0
    done = _eval_process(
        [*TINY, "--episodes", "4", "--out", str(local_first), "--executor", "ray", "--address", ray_head],
        ray_env,
        timeout_s=400,
    )
    assert done.returncode == 0, done.stderr[-3000:]

    # no --address: a Ray of --workers CPUs started for the run, and stopped with it
    done = _eval_process(
        [*TINY, "--episodes", "2", "--out", str(ray_first), "--executor", "ray"], ray_env, timeout_s=400
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert eval_main([*TINY, "--episodes", "4", "--out", str(ray_first)]) == 0

    for out in (local_first, ray_first):
        _same_as_plain(out, plain, episodes=4, pictures=3)


def test_an_address_nothing_answers_at_is_refused_in_one_line_before_anything_is_written(tmp_path, ray_env):
    out = tmp_path / "run"
    port = free_port()  # bound and released: nothing listens there
    t0 = time.monotonic()
    done = _eval_process(
        [*TINY, "--episodes", "1", "--out", str(out), "--executor", "ray", "--address", f"127.0.0.1:{port}"],
        ray_env,
        timeout_s=60,
    )
    assert done.returncode == 2
    (line,) = [x for x in done.stderr.splitlines() if x.strip()]
    assert line.startswith(f"goalvlm eval: --address 127.0.0.1:{port}: no Ray cluster answers there")
    assert "Traceback" not in done.stderr and not out.exists()
    assert time.monotonic() - t0 < 45  # Ray itself would retry for minutes


@pytest.mark.parametrize(
    "address",
    [
        "nohost",
        "127.0.0.1",
        "127.0.0.1:0",
        "127.0.0.1:70000",
        "host:port",
        "ray://",
        "http://127.0.0.1:6379",
        "127.0.0.1:6379/x",
    ],
)
def test_a_malformed_address_is_refused_in_one_line(address, tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        eval_main([*TINY, "--out", str(tmp_path / "run"), "--executor", "ray", "--address", address])
    assert stop.value.code == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("goalvlm eval: argument --address:") and not (tmp_path / "run").exists()


def test_an_address_without_the_ray_executor_is_refused(tmp_path, capsys):
    assert eval_main([*TINY, "--out", str(tmp_path / "run"), "--address", "127.0.0.1:6379"]) == 2
    assert "--address names a Ray cluster: it needs --executor ray" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_cluster_address_is_host_and_port_or_a_ray_client_url():
    for address in ("127.0.0.1:6379", "head.example:6379", "[::1]:6379", "ray://head.example:10001"):
        assert parse_address(address) == address


@pytest.mark.slow
def test_ctrl_c_cancels_the_tasks_and_keeps_the_finished_episodes(tmp_path, ray_head, ray_env):
    out = tmp_path / "run"
    args = [*TINY, "--episodes", "6", "--out", str(out), "--executor", "ray", "--address", ray_head]
    run = subprocess.Popen(
        [sys.executable, "-m", "goalvlm.cli", "eval", *args],
        env=ray_env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        preexec_fn=_interruptible,
    )
    try:
        deadline = time.monotonic() + 240
        while not list((out / "episodes").glob("*.json")) and run.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        run.send_signal(signal.SIGINT)
        _, stderr = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode == 130, stderr[-3000:]
    assert "interrupted; finished episodes are kept" in stderr
    kept = _records(out)
    assert 1 <= len(kept) < 6 and all(r["subtasks"] for r in kept.values())
