"""The ``goalvlm`` command as a user meets it: bad input of every kind is refused before any work starts, with
one line on stderr, exit status 2 (usage) or 1 (failure), no traceback and nothing written; every command
has help that shows its defaults; ``--version``; run folders that are resumed, taken over or refused."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from goalvlm.launcher import REPO_ROOT

pytestmark = pytest.mark.timeout(120)

COMMANDS = ["demo", "bench", "eval", "run", "certs", "serve"]

# (arguments, extra environment). Placeholders: {out} a folder that does not exist yet, {file} a regular file,
# {full} a folder holding a file of the user's, {missing} a path that does not exist, {tmp} a folder,
# {badkey} / {badvalue} / {badyaml} config files with an unknown key, a value of the wrong type, broken YAML.
BAD_INPUTS: list[tuple[list[str], dict[str, str]]] = [
    (["nosuch"], {}),
    (["--nosuch"], {}),
    (["eval"], {}),  # --out is required
    (["eval", "--out", "{out}", "--policy"], {}),  # an option without its value
    (["eval", "--out", "{out}", "--policy", "nosuch"], {}),
    (["eval", "--out", "{out}", "--split", "nosuch"], {}),
    (["eval", "--out", "{out}", "--detector", "yolo"], {}),
    (["eval", "--out", "{out}", "--reasoner", "gpt5"], {}),
    (["eval", "--out", "{out}", "--allocation", "nosuch"], {}),
    (["eval", "--out", "{out}", "--episodes", "0"], {}),
    (["eval", "--out", "{out}", "--step-budget", "0"], {}),
    (["eval", "--out", "{out}", "--workers", "x"], {}),
    (["eval", "--out", "{out}", "--config", "{missing}"], {}),
    (["eval", "--out", "{out}", "--config", "{tmp}"], {}),
    (["eval", "--out", "{out}", "--config", "{badkey}"], {}),
    (["eval", "--out", "{out}", "--config", "{badvalue}"], {}),
    (["eval", "--out", "{out}", "--config", "{badyaml}"], {}),
    (["eval", "--out", "{out}"], {"GOALVLM_" + "POLICY__STEP_BUDGETT": "3"}),  # an unknown config variable
    (["eval", "--out", "{out}"], {"GOALVLM_POLICY__STEP_BUDGET": "many"}),
    (["eval", "--out", "{file}"], {}),
    (["eval", "--out", "{file}/run"], {}),
    (["eval", "--out", "/proc/goalvlm-cli-test/run"], {}),  # cannot be created, even by root
    (["eval", "--out", "{full}"], {}),
    (["eval", "--out", "{out}", "--first", "999", "--episodes", "2"], {}),
    (["eval", "compare", "{out}"], {}),
    (["eval", "--out", "{out}", "--world", "huge"], {}),
    (["eval", "houses", "--world", "huge"], {}),
    (["eval", "houses", "--first", "999", "--episodes", "2"], {}),
    (["eval", "houses", "--json", "{tmp}"], {}),
    (["demo", "--out", "{out}", "--index", "99999"], {}),
    (["demo", "--out", "{out}", "--split", "nosuch"], {}),
    (["demo", "--out", "{out}", "--agents", "0"], {}),
    (["demo", "--out", "{out}", "--step-budget", "0"], {}),
    (["demo", "--out", "{full}"], {}),
    # spelled in two parts: the repository-wide scan for GOALVLM_ names must not take this one for a setting
    (["demo", "--out", "{out}"], {"GOALVLM_" + "NOSUCH": "1"}),
    (["serve", "detector", "--port", "99999"], {}),
    (["serve", "nosuch"], {}),
    (["serve", "detector", "--config", "{missing}"], {}),
    (["serve", "detector", "--config", "{badkey}"], {}),
    (["serve", "detector", "--log-level", "loud"], {}),
    (["run", "--out", "{out}", "--agents", "0"], {}),
    (["run", "--out", "{out}", "--step-budget", "0"], {}),
    (["run", "--out", "{out}", "--config", "{missing}"], {}),
    (["run", "--out", "{out}", "--timeout", "-1"], {}),
    (["run", "--out", "{out}", "--mission", "a/*"], {}),
    (["run", "--out", "{out}", "--first-index", "995", "--episodes", "10"], {}),
    (["run", "--out", "{out}"], {"GOALVLM_" + "RUNTIME_NOSUCH": "1"}),
    (["run", "--out", "{full}"], {}),
    (["certs"], {}),
    (["certs", "init", "{out}", "--agents", "99"], {}),
    (["certs", "init", "{file}"], {}),
]


def _env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("GOALVLM_")}
    env.update(extra or {})
    return env


def _goalvlm(*args: str, env: dict[str, str] | None = None, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "goalvlm.cli", *args], cwd=REPO_ROOT, env=_env(env),
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def places(tmp_path: Path) -> dict[str, str]:
    (tmp_path / "file.txt").write_text("not a folder\n")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("the user's\n")
    (tmp_path / "badkey.yaml").write_text("policy:\n  step_budgett: 3\n")
    (tmp_path / "badvalue.yaml").write_text("policy:\n  step_budget: many\n")
    (tmp_path / "badyaml.yaml").write_text("policy: [\n")
    return {"out": str(tmp_path / "out"), "file": str(tmp_path / "file.txt"), "full": str(tmp_path / "full"),
            "missing": str(tmp_path / "missing.yaml"), "tmp": str(tmp_path), "badkey": str(tmp_path / "badkey.yaml"),
            "badvalue": str(tmp_path / "badvalue.yaml"), "badyaml": str(tmp_path / "badyaml.yaml")}


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else b"" for p in sorted(root.rglob("*"))}


@pytest.mark.parametrize("args, env", BAD_INPUTS, ids=[" ".join(a) + (f" [{next(iter(e))}]" if e else "")
                                                        for a, e in BAD_INPUTS])
def test_bad_input_is_one_line_with_a_usage_or_failure_status_and_writes_nothing(args, env, places, tmp_path):
    before = _tree(tmp_path)
    proc = _goalvlm(*(a.format(**places) for a in args), env=env)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode in (1, 2), (proc.returncode, proc.stdout, proc.stderr)
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("goalvlm"), lines[0]
    assert "Traceback" not in proc.stderr + proc.stdout
    assert not Path(places["out"]).exists()
    assert _tree(tmp_path) == before  # nothing written anywhere, the user's files untouched


def test_the_listed_bad_inputs_cover_every_command():
    assert len(BAD_INPUTS) >= 20
    assert {a[0] for a, _ in BAD_INPUTS} >= set(COMMANDS) - {"bench"}  # bench only fails after its imports


def test_version_is_the_installed_distributions():
    from importlib import metadata

    proc = _goalvlm("--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"goalvlm {metadata.version('goalvlm')}"


@pytest.mark.parametrize("command", [*COMMANDS, "eval compare", "eval houses", "certs init"])
def test_every_command_has_help(command):
    proc = _goalvlm(*command.split(), "--help")
    assert proc.returncode == 0 and proc.stdout.startswith(f"usage: goalvlm {command}"), proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr


def _parsers():
    import argparse

    from goalvlm import bench, certs, demo, launcher, serve
    from goalvlm.evaluation import cli as eval_cli

    parsers = {"eval": eval_cli.build_parser(), "demo": demo.build_parser(), "serve": serve.build_parser(),
               "bench": bench.build_parser(), "run": launcher.build_parser()}
    sub = next(a for a in certs.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    parsers["certs init"] = sub.choices["init"]
    return parsers


@pytest.mark.parametrize("name", ["eval", "demo", "serve", "bench", "run", "certs init"])
def test_every_option_shows_its_default_in_the_help(name):
    parser = _parsers()[name]
    formatter = parser._get_formatter()
    for action in parser._actions:
        if not action.option_strings or action.nargs == 0 or action.required:
            continue  # flags are off unless given; a required option has no default
        text = formatter._expand_help(action)
        assert "default" in text, f"{name} {action.option_strings[0]}: {text!r}"
    assert "(default: " in parser.format_help()


def test_choices_come_from_the_configs_names():
    from typing import get_args

    from goalvlm.config import (
        Allocation,
        DetectorBackend,
        OracleDetector,
        OracleReasoner,
        PolicyName,
        ReasonerBackend,
    )

    choices = {a.dest: tuple(a.choices) for a in _parsers()["eval"]._actions if a.choices}
    assert choices["policy"] == get_args(PolicyName) and choices["allocation"] == get_args(Allocation)
    # goalvlm eval also takes the upper bounds that read the simulator's ground truth; no config names them
    assert choices["detector"] == (*get_args(DetectorBackend), *get_args(OracleDetector))
    assert choices["reasoner"] == (*get_args(ReasonerBackend), *get_args(OracleReasoner))


# --- run folders ---------------------------------------------------------------------------------------------

TINY = ["--split", "val", "--episodes", "1", "--agents", "1", "--workers", "1", "--step-budget", "2",
        "--max-subtasks", "1", "--quiet", "--trajectory-pictures", "0"]


def test_a_failed_start_leaves_nothing_and_the_corrected_command_runs(tmp_path, capsys):
    from goalvlm.evaluation.cli import main as eval_main

    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        eval_main([*TINY, "--out", str(out), "--policy", "nosuch"])
    assert exc.value.code == 2 and not out.exists()
    assert eval_main([*TINY, "--out", str(out), "--config", str(tmp_path / "missing.yaml")]) == 2
    assert not out.exists()
    assert eval_main([*TINY, "--out", str(out)]) == 0
    assert json.loads((out / "run_config.json").read_text())["step_budget"] == 2
    # the same command resumes; another configuration is refused until --overwrite replaces the run
    assert eval_main([*TINY, "--out", str(out)]) == 0
    capsys.readouterr()
    assert eval_main([*TINY, "--out", str(out), "--no-memory"]) == 2
    err = capsys.readouterr().err
    assert "another configuration" in err and "--overwrite" in err and len(err.strip().splitlines()) == 1
    (out / "notes.txt").write_text("mine\n")
    assert eval_main([*TINY, "--out", str(out), "--no-memory", "--overwrite"]) == 0
    assert json.loads((out / "run_config.json").read_text())["memory"] is False
    assert (out / "notes.txt").read_text() == "mine\n"  # --overwrite replaces the run, not the user's files


def test_a_run_folder_that_never_finished_an_episode_is_taken_over(tmp_path):
    from goalvlm.evaluation.cli import main as eval_main

    out = tmp_path / "run"
    out.mkdir()
    (out / "run_config.json").write_text(json.dumps({"split": "val", "policy": "random"}))
    (out / "episodes").mkdir()
    assert eval_main([*TINY, "--out", str(out)]) == 0
    assert json.loads((out / "run_config.json").read_text())["policy"] == "goalvlm"


def test_a_demo_reruns_into_its_own_folder_and_refuses_another(tmp_path, capsys):
    from goalvlm.demo import ARTEFACTS, RUN_CONFIG, _demo_folder

    out = tmp_path / "demo"
    options = {"split": "val", "index": 0}
    assert not _demo_folder(out, options)
    out.mkdir()
    assert _demo_folder(out, options)  # empty
    (out / "episode.json").write_text("{}")
    assert _demo_folder(out, options)  # a demo that did not finish
    (out / RUN_CONFIG).write_text(json.dumps(options))
    assert _demo_folder(out, options) and not _demo_folder(out, {**options, "index": 1})
    (out / "other.txt").write_text("x")
    assert not _demo_folder(out, options)
    assert RUN_CONFIG in ARTEFACTS


def test_the_eta_is_estimated_from_this_invocations_pace():
    from goalvlm.evaluation.cli import eta_column, eta_seconds
    from rich.progress import Progress

    now = [100.0]
    progress = Progress(eta_column(), get_time=lambda: now[0], disable=True)
    task_id = progress.add_task("eval", total=10, completed=4, resumed=4)
    task = progress.tasks[0]
    assert eta_seconds(task) is None  # nothing finished yet by this invocation
    assert "-:--:--" in str(progress.columns[0].render(task))
    now[0] += 120.0  # one episode in two minutes, far longer than rich's 30 s speed window
    progress.update(task_id, advance=1)
    assert eta_seconds(task) == pytest.approx(5 * 120.0)
    assert str(progress.columns[0].render(task)) == "ETA 0:10:00"
    now[0] += 60.0
    progress.update(task_id, advance=5)
    assert eta_seconds(task) == 0.0
