"""Configuration never silently ignores a mistake: an unknown key of a YAML file, of the arguments or of the
environment (``GOALVLM_<SECTION>__<FIELD>``, ``GOALVLM_RUNTIME_<NAME>``) is an error naming the nearest valid
key, and a name outside a ``Literal`` set (a backend, a policy, a mode) is refused by validation."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import get_args

import pytest
from goalvlm.config import (
    NOT_CONFIG_VARIABLES,
    Allocation,
    DetectorBackend,
    GoalVLMConfig,
    PolicyName,
    ReasonerBackend,
    UnknownConfigKey,
    check_config_environment,
)
from goalvlm.runtime.settings import RuntimeSettings, check_runtime_environment
from pydantic import ValidationError

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def clean_environment(monkeypatch):
    for key in [k for k in os.environ if k.upper().startswith("GOALVLM_")]:
        monkeypatch.delenv(key)


def _yaml(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "station.yaml"
    path.write_text(text)
    return path


# --- YAML and arguments -------------------------------------------------------------------------------------


def test_a_misspelled_yaml_key_names_the_nearest_valid_key(tmp_path):
    path = _yaml(tmp_path, "policy:\n  use_memroy: false\n")
    with pytest.raises(UnknownConfigKey) as exc:
        GoalVLMConfig.load(path)
    assert str(exc.value) == f"unknown config key 'policy.use_memroy' in {path}; did you mean 'policy.use_memory'?"
    assert isinstance(exc.value, ValueError)  # what `goalvlm serve` and `goalvlm eval` report as a bad config


def test_a_misspelled_yaml_section_names_the_nearest_section(tmp_path):
    path = _yaml(tmp_path, "detectr:\n  backend: sim\n")
    with pytest.raises(UnknownConfigKey, match=r"unknown config key 'detectr' in .*; did you mean 'detector'\?"):
        GoalVLMConfig.load(path)


def test_every_unknown_yaml_key_is_named_on_one_line(tmp_path):
    path = _yaml(tmp_path, "policy:\n  use_memroy: false\nmapping:\n  resolution: 0.1\n")
    with pytest.raises(UnknownConfigKey) as exc:
        GoalVLMConfig.load(path)
    message = str(exc.value)
    assert "\n" not in message
    assert "'policy.use_memroy' (did you mean 'policy.use_memory'?)" in message
    assert "'mapping.resolution' (did you mean 'mapping.resolution_m'?)" in message


def test_an_unknown_key_in_the_arguments_names_the_nearest_valid_key():
    expected = r"'detector\.backnd' in the arguments of GoalVLMConfig\.load; did you mean 'detector\.backend'"
    with pytest.raises(UnknownConfigKey, match=expected):
        GoalVLMConfig.load(detector={"backnd": "sim"})
    with pytest.raises(UnknownConfigKey, match=r"'reasoner\.urll' in the arguments; did you mean 'reasoner\.url'"):
        GoalVLMConfig(reasoner={"urll": "http://x"})


# --- the environment: GOALVLM_<SECTION>__<FIELD> -------------------------------------------------------------


def test_a_misspelled_env_section_names_the_nearest_variable(monkeypatch):
    monkeypatch.setenv("GOALVLM_POLCY__NAME", "random")
    with pytest.raises(UnknownConfigKey) as exc:
        GoalVLMConfig()
    assert str(exc.value) == ("unknown config variable 'GOALVLM_POLCY__NAME' in the environment; "
                              "did you mean 'GOALVLM_POLICY__NAME'?")


def test_a_misspelled_env_field_names_the_nearest_variable(monkeypatch, tmp_path):
    monkeypatch.setenv("GOALVLM_POLICY__NAMEE", "random")
    with pytest.raises(UnknownConfigKey, match="'GOALVLM_POLICY__NAMEE' .*did you mean 'GOALVLM_POLICY__NAME'"):
        GoalVLMConfig.load(_yaml(tmp_path, "policy:\n  name: goalvlm\n"))


def test_a_single_underscore_between_section_and_field_is_refused(monkeypatch):
    monkeypatch.setenv("GOALVLM_MAPPING_RESOLUTION_M", "0.1")
    with pytest.raises(UnknownConfigKey, match="did you mean 'GOALVLM_MAPPING__RESOLUTION_M'"):
        GoalVLMConfig()


def test_a_misspelled_runtime_prefix_is_refused_by_the_config_naming_the_runtime_variable(monkeypatch):
    monkeypatch.setenv("GOALVLM_RUNTIM_SPLIT", "val")
    with pytest.raises(UnknownConfigKey, match="did you mean 'GOALVLM_RUNTIME_SPLIT'"):
        GoalVLMConfig()


def test_a_valid_env_override_still_works_over_the_file(monkeypatch, tmp_path):
    path = _yaml(tmp_path, "policy:\n  name: goalvlm\n  use_memory: true\nmapping:\n  resolution_m: 0.1\n")
    monkeypatch.setenv("GOALVLM_POLICY__NAME", "nearest-frontier")
    monkeypatch.setenv("goalvlm_policy__use_memory", "false")  # pydantic-settings reads names in any case
    monkeypatch.setenv("GOALVLM_BUS__CONNECT", '["tcp/zenohd:7447"]')
    monkeypatch.setenv("GOALVLM_SIM", '{"num_agents": 3}')  # a whole section as JSON
    cfg = GoalVLMConfig.load(path)
    assert cfg.policy.name == "nearest-frontier" and cfg.policy.use_memory is False
    assert cfg.mapping.resolution_m == 0.1 and cfg.bus.connect == ["tcp/zenohd:7447"] and cfg.sim.num_agents == 3


def test_runtime_and_compose_variables_are_no_config_mistakes(monkeypatch):
    monkeypatch.setenv("GOALVLM_RUNTIME_READY_FILE", "/tmp/ready")
    monkeypatch.setenv("GOALVLM_RUNTIME_AGENT_ID", "1")
    for name in NOT_CONFIG_VARIABLES:  # compose.yaml's host-side volume sources
        monkeypatch.setenv(name, "./models")
    GoalVLMConfig()
    monkeypatch.setenv("GOALVLM_POLICY__NAME", "random")
    rt = RuntimeSettings()
    assert rt.ready_file == "/tmp/ready" and rt.agent_id == 1


# --- the environment: GOALVLM_RUNTIME_<NAME> -----------------------------------------------------------------


def test_an_unknown_runtime_variable_names_the_nearest_runtime_setting(monkeypatch):
    monkeypatch.setenv("GOALVLM_RUNTIME_AGENTID", "3")
    with pytest.raises(UnknownConfigKey) as exc:
        RuntimeSettings()
    assert str(exc.value) == ("unknown runtime variable 'GOALVLM_RUNTIME_AGENTID' in the environment; "
                              "did you mean 'GOALVLM_RUNTIME_AGENT_ID'?")
    GoalVLMConfig()  # not the method config's business


def test_an_unknown_runtime_keyword_is_refused():
    with pytest.raises(ValidationError, match="agentid"):
        RuntimeSettings(agentid=3)


def test_every_goalvlm_variable_the_repository_sets_is_read_by_someone():
    pattern = re.compile(r"\bGOALVLM_[A-Z0-9_]*[A-Z0-9]\b")  # placeholders end in _ (GOALVLM_GATEWAY__*)
    files = [ROOT / "compose.yaml", ROOT / "Makefile", *(ROOT / "deploy").rglob("*"),
             *(ROOT / "shared").rglob("*.py"), *(ROOT / "services").rglob("*.py"), *(ROOT / "tests").rglob("*.py")]
    names = set()
    for path in files:
        if path.is_file() and path.name != Path(__file__).name:
            names |= set(pattern.findall(path.read_text(errors="replace")))
    assert "GOALVLM_RUNTIME_READY_FILE" in names and "GOALVLM_BUS__MODE" in names
    for name in sorted(names):
        check_config_environment({name: ""})
        check_runtime_environment({name: ""})


# --- Literal names ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("yaml_text", "field", "allowed"), [
    ("detector:\n  backend: yolo\n", "detector.backend", "'sim', 'sam3' or 'http'"),
    ("reasoner:\n  backend: gpt5\n", "reasoner.backend", "'prior', 'openai', 'transformers' or 'http'"),
    ("reasoner:\n  chain_mode: stages\n", "reasoner.chain_mode", "'all' or 'chain'"),
    ("policy:\n  name: nearest_frontier\n", "policy.name", "'goalvlm', 'nearest-frontier' or 'random'"),
    ("coordination:\n  allocation: hungarian\n", "coordination.allocation", "'greedy', 'optimal' or 'none'"),
    ("bus:\n  mode: router\n", "bus.mode", "'peer' or 'client'"),
    ("gateway:\n  source: webcam\n", "gateway.source", "'recording', 'realsense' or 'none'"),
    ("gateway:\n  pose_source: mocap\n", "gateway.pose_source", "'vehicle' or 'recording'"),
    ("gateway:\n  mocap_forward: vicon\n", "gateway.mocap_forward", "'none', 'vision_position_estimate' or 'odometry'"),
    ("gateway:\n  rgb_codec: webp\n", "gateway.rgb_codec", "'zlib', 'png' or 'jpeg'"),
])
def test_an_invalid_literal_value_is_refused_with_the_allowed_names(tmp_path, yaml_text, field, allowed):
    with pytest.raises(ValidationError) as exc:
        GoalVLMConfig.load(_yaml(tmp_path, yaml_text))
    assert f"{field}\n  Input should be {allowed}" in str(exc.value)


def test_an_invalid_literal_value_in_the_environment_is_refused(monkeypatch):
    monkeypatch.setenv("GOALVLM_DETECTOR__BACKEND", "yolo")
    with pytest.raises(ValidationError, match=r"detector\.backend\n  Input should be 'sim', 'sam3' or 'http'"):
        GoalVLMConfig()


def test_the_literal_names_are_the_names_their_consumers_know():
    from goalvlm.agent import POLICIES
    from goalvlm.backends import DETECTORS, REASONERS
    from goalvlm.coordination import ALLOCATIONS

    assert set(get_args(DetectorBackend)) == set(DETECTORS)
    assert set(get_args(ReasonerBackend)) == set(REASONERS)
    assert set(get_args(PolicyName)) == set(POLICIES)
    assert set(get_args(Allocation)) == set(ALLOCATIONS)


# --- the CLIs refuse a mistake before any work starts ------------------------------------------------------------


def test_goalvlm_eval_refuses_an_unknown_backend_before_any_work(tmp_path, capsys):
    from goalvlm.evaluation.cli import build_parser

    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--out", str(tmp_path / "run"), "--detector", "yolo"])
    assert exc.value.code == 2 and "invalid choice: 'yolo'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--out", str(tmp_path / "run"), "--reasoner", "gpt5"])


def test_goalvlm_eval_refuses_a_misspelled_variable_before_any_worker(monkeypatch, tmp_path, capsys):
    from goalvlm.evaluation.cli import main

    monkeypatch.setenv("GOALVLM_MAPPING__RESOLUTON_M", "0.1")
    assert main(["--out", str(tmp_path / "run"), "--episodes", "1"]) == 2
    assert "did you mean 'GOALVLM_MAPPING__RESOLUTION_M'" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_goalvlm_run_refuses_a_misspelled_variable_before_any_service(monkeypatch, tmp_path, capsys):
    from goalvlm.launcher import main

    monkeypatch.setenv("GOALVLM_RUNTIME_FUSION_SINC", "false")
    assert main(["--out", str(tmp_path / "run")]) == 2
    assert "did you mean 'GOALVLM_RUNTIME_FUSION_SYNC'" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
