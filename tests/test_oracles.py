"""The component oracles of goalvlm eval: ground-truth rankings and detections on a known house, their refusal
everywhere but the evaluation runner, and the embedded prior reasoner kept apart from the world generator."""

from __future__ import annotations

import ast
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from goalvlm.evaluation.ground_truth import SubtaskTruth, category_room_affinity, goal_room_affinity
from goalvlm.evaluation.oracles import GEODESIC_SCALE_M, GeodesicOracle, GroundTruthDetector, Oracles, SemanticOracle
from goalvlm.perception import FrontierQuery, GroundTruth, InstanceInfo, ReasonRequest, ReasonResult

SHARED = Path(__file__).resolve().parents[1] / "shared"
GENERATOR = ("goalvlm.sim.house", "goalvlm.sim.categories", "goalvlm.sim.episodes")


class FixedReasoner:
    """A stand-in for the configured reasoner: the oracles keep its gate, room and caption."""

    name = "fixed"

    def __init__(self) -> None:
        self.requests: list[ReasonRequest] = []

    def reason(self, request: ReasonRequest) -> ReasonResult:
        self.requests.append(request)
        return ReasonResult(caption="fixed", room_type="kitchen", room_probabilities={"kitchen": 1.0}, gate=0.25,
                            frontier_scores={f.frontier_id: 1.0 / len(request.frontiers) for f in request.frontiers},
                            backend=self.name)


@pytest.fixture(scope="module")
def house():
    """House 23, of four rooms (bedroom, bathroom, kitchen, living room), with one refrigerator in the kitchen."""
    from goalvlm.sim.house import generate_house
    from goalvlm.sim.navigation import NavigationGrid

    scene = generate_house(23)
    return scene, NavigationGrid(scene)


def navigable_point_in(nav, room) -> tuple[float, float]:
    """The navigable cell of ``room`` nearest its centre."""
    rows, cols = np.nonzero(nav.navigable)
    xs, ys = np.array([nav.to_world(r, c) for r, c in zip(rows, cols, strict=True)]).T
    x0, y0, x1, y1 = room.bounds
    inside = (xs > x0 + 0.3) & (xs < x1 - 0.3) & (ys > y0 + 0.3) & (ys < y1 - 0.3)
    cx, cy = room.center
    best = np.argmin(np.where(inside, np.hypot(xs - cx, ys - cy), np.inf))
    return float(xs[best]), float(ys[best])


def truth_targets(scene) -> list[int]:
    return [i for i, inst in scene.instances.items() if inst.category == "refrigerator"]


def fridge_subtask(scene, nav) -> tuple[SubtaskTruth, dict[str, tuple[float, float]]]:
    truth = SubtaskTruth(scene, nav, success_radius_m=1.0)
    truth.begin("refrigerator", "refrigerator", truth_targets(scene))
    return truth, {room.room_type: navigable_point_in(nav, room) for room in scene.rooms}


def queries(points: list[tuple[float, float]]) -> list[FrontierQuery]:
    return [FrontierQuery(i + 1, 3.0, 0.0, world_xy=p) for i, p in enumerate(points)]


def test_the_semantic_oracle_puts_the_frontier_in_the_kitchen_first_for_a_refrigerator(house):
    truth, points = fridge_subtask(*house)
    base = FixedReasoner()
    rooms = ["bedroom", "kitchen", "living room", "bathroom"]
    result = SemanticOracle(truth, base).reason(
        ReasonRequest(goal="refrigerator", frontiers=queries([points[r] for r in rooms])))
    scores = [result.frontier_scores[i + 1] for i in range(len(rooms))]
    # the generator puts a refrigerator in a kitchen (0.95) or a garage, never in the other three
    assert scores == pytest.approx([0.0, 1.0, 0.0, 0.0])
    assert result.backend == "oracle-semantic"
    assert (result.gate, result.room_type, result.caption) == (0.25, "kitchen", "fixed")  # the base's answers
    assert base.requests[0].frontiers == []  # the base is not asked to rank


def test_the_semantic_oracle_ranks_uniformly_where_no_frontier_lies_in_a_likely_room(house):
    truth, points = fridge_subtask(*house)
    result = SemanticOracle(truth, FixedReasoner()).reason(
        ReasonRequest(goal="refrigerator", frontiers=queries([points["bedroom"], (50.0, 50.0)])))
    assert list(result.frontier_scores.values()) == pytest.approx([0.5, 0.5])  # outside every room: no room at all


def test_a_description_is_taken_at_its_word_for_the_room_it_names():
    affinity = goal_room_affinity("the red mug on the desk in the office", "mug")
    assert affinity["office"] == 1.0 and sum(affinity.values()) == 1.0
    assert goal_room_affinity("mug", "mug") == category_room_affinity("mug")


def test_a_thing_that_comes_with_an_anchor_has_the_anchors_rooms():
    nightstand = category_room_affinity("nightstand")  # no room of its own: it comes beside a bed
    assert nightstand["bedroom"] > 0.5 and nightstand["kitchen"] == 0.0
    assert set(category_room_affinity("window").values()) == {1.0}  # an opening: in any room


def test_the_geodesic_oracle_ranks_frontiers_by_their_true_distance_to_the_target(house):
    scene, nav = house
    truth, points = fridge_subtask(scene, nav)
    rooms = ["kitchen", "living room", "bedroom"]
    result = GeodesicOracle(truth, FixedReasoner()).reason(
        ReasonRequest(goal="refrigerator", frontiers=queries([points[r] for r in rooms] + [(50.0, 50.0)])))
    (fridge,) = truth_targets(scene)
    d = np.array([nav.geodesic_distance(points[r], [fridge], radius=1.0) for r in rooms])  # as the judge measures
    assert np.all(np.isfinite(d)) and len(set(d.round(3))) == 3
    weights = np.exp(-(d - d.min()) / GEODESIC_SCALE_M)
    expected = list(weights / weights.sum()) + [0.0]  # off the house: unreachable, never chosen
    scores = [result.frontier_scores[i + 1] for i in range(4)]
    assert scores == pytest.approx(expected)
    assert np.argsort(scores[:3])[::-1].tolist() == np.argsort(d).tolist()  # nearest to the target first
    assert result.backend == "oracle-geodesic" and sum(result.frontier_scores.values()) == pytest.approx(1.0)


def test_a_reasoner_oracle_answers_only_the_subtasks_goal_and_only_in_process(house):
    truth, points = fridge_subtask(*house)
    oracle = GeodesicOracle(truth, FixedReasoner())
    with pytest.raises(ValueError, match="knows the subtask's goal 'refrigerator', not 'sofa'"):
        oracle.reason(ReasonRequest(goal="sofa", frontiers=queries([points["kitchen"]])))
    with pytest.raises(ValueError, match="has no world_xy"):
        oracle.reason(ReasonRequest(goal="refrigerator", frontiers=[FrontierQuery(1, 2.0, 0.0)]))
    gate_only = oracle.reason(ReasonRequest(goal="refrigerator", frontiers=[]))
    assert gate_only.gate == 0.25 and gate_only.frontier_scores == {}


def frame() -> GroundTruth:
    ids = np.zeros((20, 30), np.int32)
    ids[2:8, 2:10] = 1  # a sofa
    ids[3:5, 4:6] = 2  # a cushion on it, with a description
    ids[10:16, 2:8] = 3  # a kitchen sink
    ids[10:16, 10:16] = 4  # an office chair
    ids[10:16, 20:26] = 5  # a chair
    ids[18, 28:30] = 6  # two pixels of a mug: too few to resolve
    infos = {1: InstanceInfo(1, "sofa"),
             2: InstanceInfo(2, "cushion", "the red cushion on the sofa in the living room"),
             3: InstanceInfo(3, "kitchen sink"), 4: InstanceInfo(4, "office chair"), 5: InstanceInfo(5, "chair"),
             6: InstanceInfo(6, "mug")}
    return GroundTruth(instance_ids=ids, instances=infos)


def test_the_oracle_detector_returns_the_exact_pixels_of_every_instance_a_prompt_names():
    gt = frame()
    detector = GroundTruthDetector(SubtaskTruth(None, None, 1.0))
    prompts = ["sofa", "The red cushion on the sofa in the living room", "sink", "chair", "mug", "bed"]
    found = {(d.prompt, int(np.unique(gt.instance_ids[d.mask])[0])) for d in detector.detect(None, prompts, 0.9, gt)}
    # "sink" is a broader name no category has: it names the kitchen sink; "chair" is a category of its own and
    # does not name the office chair; the mug is too small to be seen; there is no bed
    assert found == {("sofa", 1), ("The red cushion on the sofa in the living room", 2), ("sink", 3), ("chair", 5)}
    for d in detector.detect(None, prompts, 0.9, gt):
        (iid,) = np.unique(gt.instance_ids[d.mask])
        assert d.score == 1.0 and np.array_equal(d.mask, gt.instance_ids == iid) and d.label == d.prompt
        rows, cols = np.nonzero(d.mask)
        assert d.box == (cols.min(), rows.min(), cols.max() + 1, rows.max() + 1)


def test_the_oracle_detector_refuses_a_frame_without_ground_truth():
    with pytest.raises(ValueError, match="ground truth"):
        GroundTruthDetector(SubtaskTruth(None, None, 1.0)).detect(np.zeros((4, 4, 3), np.uint8), ["sofa"])


def test_no_config_and_so_no_service_can_name_an_oracle(monkeypatch, capsys):
    from goalvlm.config import GoalVLMConfig
    from goalvlm.serve import main as serve_main
    from pydantic import ValidationError

    for section, name in (("REASONER", "oracle-semantic"), ("REASONER", "oracle-geodesic"), ("DETECTOR", "oracle")):
        monkeypatch.setenv(f"GOALVLM_{section}__BACKEND", name)
        with pytest.raises(ValidationError, match=f"only goalvlm eval --{section.lower()} {name} runs it"):
            GoalVLMConfig()
        monkeypatch.delenv(f"GOALVLM_{section}__BACKEND")
    monkeypatch.setenv("GOALVLM_REASONER__BACKEND", "oracle-semantic")
    assert serve_main(["reasoner"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "upper bound that reads the simulator's ground truth" in err


def test_an_oracle_needs_the_ground_truth_only_the_runner_has():
    from goalvlm.evaluation.runner import config_for, make_backends

    cfg = config_for({"split": "train", "agents": 1, "reasoner": "oracle-geodesic"})
    assert cfg.reasoner.backend == "prior"  # the configured reasoner stays: it answers the gate
    with pytest.raises(ValueError, match="only the evaluation runner holds"):
        make_backends(cfg, Oracles(reasoner="oracle-geodesic"))
    assert Oracles.from_options({"detector": "sim", "reasoner": "prior"}) == Oracles() and not Oracles()


def _module_file(name: str) -> Path | None:
    base = SHARED.joinpath(*name.split("."))
    return next((p for p in (base.with_suffix(".py"), base / "__init__.py") if p.is_file()), None)


def _imports(name: str) -> set[str]:
    """Every goalvlm module ``name`` imports anywhere in its code (function bodies too: a lazy import is a
    path as well), with the packages on the way."""
    path = _module_file(name)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    named: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            named |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            named |= {base} | {f"{base}.{a.name}" for a in node.names}
    found = set()
    for dotted in named:
        parts = dotted.split(".")
        found |= {".".join(parts[:i]) for i in range(1, len(parts) + 1) if _module_file(".".join(parts[:i]))}
    return {m for m in found if m.startswith("goalvlm")}


def test_no_import_path_from_the_prior_reasoner_reaches_the_world_generator_or_the_oracles():
    seen, todo = set(), ["goalvlm.backends.prior"]
    while todo:
        module = todo.pop()
        if module not in seen:
            seen.add(module)
            todo += sorted(_imports(module) - seen)
    assert "goalvlm.backends.prompt_chain" in seen and "goalvlm.text" in seen  # the walk follows imports
    assert not {m for m in seen if m in GENERATOR or m.startswith("goalvlm.evaluation")}
    loaded = subprocess.run(
        [sys.executable, "-c", "import sys, goalvlm.backends.prior; print(__import__('json').dumps(sorted("
                               "m for m in sys.modules if m.startswith(('goalvlm.sim', 'goalvlm.evaluation')))))"],
        capture_output=True, text=True, check=True)
    assert json.loads(loaded.stdout) == []


def test_an_oracle_run_is_labelled_an_upper_bound_and_reaches_a_found_target(tmp_path):
    from goalvlm.evaluation.cli import main as eval_main

    out = tmp_path / "oracles"
    args = ["--split", "train", "--first", "43", "--episodes", "1", "--max-subtasks", "1", "--agents", "1",
            "--step-budget", "60", "--workers", "1", "--quiet", "--trajectory-pictures", "0",
            "--detector", "oracle", "--reasoner", "oracle-geodesic", "--out", str(out)]
    assert eval_main(args) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["method"] == "goalvlm N=1 (first 1 subtasks, oracle detector, oracle-geodesic reasoner)"
    assert results["options"]["detector"] == "oracle" and results["options"]["reasoner"] == "oracle-geodesic"
    assert results["metrics"]["SR"] == 1.0  # its target is in view from the start
    report = (out / "report.md").read_text()
    assert "> **Upper bound**: the oracle detector and the oracle-geodesic reasoner read the simulator's" in report
    assert math.isclose(results["aggregate"]["DTG"], 0.0)


class ScriptedDetector:
    """The configured detector the confirmation oracle wraps: answers the prompts it was told to, on fixed ids."""

    name = "scripted"

    def __init__(self, answers: dict[str, list[tuple[int, float]]]) -> None:
        self.answers = answers

    def detect(self, rgb, prompts, threshold=0.3, ground_truth=None):
        from goalvlm.perception import Detection

        ids = ground_truth.instance_ids
        out = []
        for prompt in prompts:
            for iid, score in self.answers.get(prompt, []):
                mask = ids == iid
                rows, cols = np.nonzero(mask)
                out.append(Detection(prompt, score, (cols.min(), rows.min(), cols.max() + 1, rows.max() + 1), mask))
        return out


def test_the_confirmation_oracle_keeps_goal_detections_on_a_target_and_drops_the_look_alikes():
    from goalvlm.evaluation.oracles import ConfirmationOracle

    gt = frame()  # the red cushion (2) on the sofa (1); a mug too small to resolve (6)
    truth = SubtaskTruth(None, None, 1.0)
    goal = "the red cushion on the sofa in the living room"
    truth.begin(goal, "cushion", [2])
    # the detector sees the description on the cushion without its head noun, and on the sofa (a look-alike)
    base = ScriptedDetector({goal: [(2, 0.4), (1, 0.7)], "sofa": [(1, 0.9)]})
    oracle = ConfirmationOracle(truth, lambda: base)
    found = oracle.detect(None, [goal, "cushion", "sofa"], 0.3, gt)
    got = sorted((d.prompt, int(np.unique(gt.instance_ids[d.mask])[0]), d.score) for d in found)
    # the sighting on the target is the goal beyond doubt (with its head noun), the sofa stays a sofa only
    assert got == [("cushion", 2, 1.0), ("sofa", 1, 0.9), (goal, 2, 1.0)]
    # what the detector never saw the oracle does not add: nothing on the cushion, nothing confirmed
    blind = ConfirmationOracle(truth, lambda: ScriptedDetector({goal: [(1, 0.7)], "sofa": [(1, 0.9)]}))
    assert [(d.prompt, d.score) for d in blind.detect(None, [goal, "cushion", "sofa"], 0.3, gt)] == [("sofa", 0.9)]
    with pytest.raises(ValueError, match="ground truth"):
        oracle.detect(None, [goal], 0.3, None)
