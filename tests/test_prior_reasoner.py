"""The embedded ``prior`` reasoner: MiniLM commonsense, deterministic, and no answer key from the world."""

from __future__ import annotations

import ast
from pathlib import Path

import goalvlm.backends.prior as prior_module
import goalvlm.backends.prompt_chain as prompt_chain_module
import numpy as np
import pytest
from goalvlm.backends import make_reasoner
from goalvlm.backends.prior import NEUTRAL_OBJECT_SIMILARITY, PriorReasoner
from goalvlm.config import ReasonerConfig
from goalvlm.perception import FrontierQuery, Reasoner, ReasonRequest


@pytest.fixture(scope="module")
def prior() -> PriorReasoner:
    return PriorReasoner()


def _best(result) -> int:
    return max(result.frontier_scores, key=result.frontier_scores.get)


def test_registry_builds_it_and_it_is_a_reasoner():
    reasoner = make_reasoner(ReasonerConfig(backend="prior"))
    assert isinstance(reasoner, Reasoner) and reasoner.name == "prior"


@pytest.mark.parametrize(
    "goal, landmarks, expected",
    [
        ("refrigerator", [["bed", "pillow"], ["stove", "sink"], ["toilet"]], 1),
        ("toilet", [["stove"], ["sofa", "tv"], ["bathtub", "towel"]], 2),
        ("bed", [["pillow", "wardrobe"], ["desk"], ["washing machine"]], 0),
        ("car", [["sofa"], ["bicycle", "tools"], ["sink"]], 1),
    ],
)
def test_frontiers_near_related_landmarks_rank_first(prior, goal, landmarks, expected):
    frontiers = [FrontierQuery(i, 2.0, 0.0, lm) for i, lm in enumerate(landmarks)]
    result = prior.reason(ReasonRequest(goal=goal, frontiers=frontiers))
    assert _best(result) == expected
    assert sum(result.frontier_scores.values()) == pytest.approx(1.0)
    assert set(result.frontier_scores) == {0, 1, 2}


def test_unexplored_frontiers_get_the_same_neutral_score_and_distance_breaks_ties(prior):
    frontiers = [FrontierQuery(10, 2.0, 0.0), FrontierQuery(11, 2.0, 1.0), FrontierQuery(12, 6.0, -1.0)]
    scores = prior.reason(ReasonRequest(goal="sink", frontiers=frontiers)).frontier_scores
    assert scores[10] == pytest.approx(scores[11])
    assert scores[12] < scores[10]
    # a frontier next to the goal itself beats unexplored ones; that is what the neutral value is for
    scores = prior.reason(ReasonRequest(goal="sink", frontiers=[*frontiers, FrontierQuery(13, 2.0, 0.0, ["sink"])]))
    assert _best(scores) == 13
    assert 0.0 < NEUTRAL_OBJECT_SIMILARITY < 1.0


def test_room_type_from_visible_labels(prior):
    bath = prior.reason(ReasonRequest(goal="towel", frontiers=[], visible_labels=["toilet", "bathtub"]))
    assert bath.room_type == "bathroom"
    assert sum(bath.room_probabilities.values()) == pytest.approx(1.0)
    kitchen = prior.reason(ReasonRequest(goal="towel", frontiers=[], visible_labels=["stove", "oven"]))
    assert kitchen.room_type == "kitchen"
    nothing = prior.reason(ReasonRequest(goal="towel", frontiers=[]))
    assert nothing.room_type == "unknown"
    assert np.ptp(list(nothing.room_probabilities.values())) == pytest.approx(0.0)


def test_gate_is_high_when_the_goal_is_in_view_and_in_its_room(prior):
    in_view = prior.reason(ReasonRequest(goal="toilet", frontiers=[], visible_labels=["toilet"])).gate
    right_room = prior.reason(ReasonRequest(goal="toilet", frontiers=[], visible_labels=["bathtub"])).gate
    wrong_room = prior.reason(ReasonRequest(goal="toilet", frontiers=[], visible_labels=["stove", "oven"])).gate
    assert in_view == pytest.approx(1.0)
    assert wrong_room < right_room <= 1.0
    assert wrong_room >= 0.0


def test_deterministic_and_ignores_the_image(prior):
    req = ReasonRequest(goal="laptop", frontiers=[FrontierQuery(1, 1.0, 0.2, ["desk"]), FrontierQuery(2, 3.0, 0.0)],
                        visible_labels=["chair"])
    a = prior.reason(req)
    b = PriorReasoner().reason(ReasonRequest(**{**req.__dict__, "rgb": np.zeros((8, 8, 3), np.uint8)}))
    assert a == b


def test_bad_requests_raise_value_error(prior):
    with pytest.raises(ValueError, match="goal"):
        prior.reason(ReasonRequest(goal="  ", frontiers=[]))
    with pytest.raises(ValueError, match="unique"):
        prior.reason(ReasonRequest(goal="cup", frontiers=[FrontierQuery(1, 1, 0), FrontierQuery(1, 2, 0)]))


def _imports(module) -> set[str]:
    tree = ast.parse(Path(module.__file__).read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_knowledge_does_not_come_from_the_world_generator():
    for module in (prior_module, prompt_chain_module):
        assert not any(name.startswith("goalvlm.sim") for name in _imports(module)), module.__name__
    # the only room knowledge is the phrasing of each room type, not an object -> room table
    rooms = prompt_chain_module.load_templates().room_types
    assert all(isinstance(v, str) for v in rooms.values())
