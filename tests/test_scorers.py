import dataclasses

import numpy as np
import pytest
from goalvlm.agent import FrontierChoice
from goalvlm.evaluation.runner import config_for, run_episode
from goalvlm.evaluation.scorers import by_position, summarise
from goalvlm.sim.episodes import generate_episode


def choice(distance_m, goal_m, reasoner, value_map, candidates, chosen) -> FrontierChoice:
    return FrontierChoice(goal="sofa", world_xy=[(0.0, 0.0)] * len(distance_m), distance_m=distance_m,
                          reasoner=reasoner, value_map=value_map, candidates=candidates, chosen=chosen,
                          goal_m=goal_m)


def test_each_scorer_is_scored_by_whether_its_best_frontier_is_nearest_the_goal():
    # frontier 2 is far from the agent but next to the goal; the reasoner knows it, the value map does not
    c = choice(distance_m=[1.0, 2.0, 4.0], goal_m=[9.0, 8.0, 1.0], reasoner=[0.2, 0.2, 0.6],
               value_map=[0.0, 1.0, 0.5], candidates=[1, 2], chosen=1)
    s = summarise([c])
    every, cand = s["every frontier"], s["candidates"]
    assert every["nearest"] == {"goal_nearest": 0.0, "regret_m": 10.0 - 5.0, "n": 1}
    assert every["reasoner"]["goal_nearest"] == 1.0 and every["reasoner"]["regret_m"] == 0.0
    assert every["value map"]["goal_nearest"] == 0.0 and every["value map"]["regret_m"] == 5.0
    assert "utility" not in every  # the policy chose among its candidates only
    # among the candidates (1, 2) the nearest is 1: 10 m against 5 m
    assert cand["nearest"]["regret_m"] == 5.0 and cand["utility"] == cand["nearest"]
    assert cand["reasoner"]["goal_nearest"] == 1.0


def test_choices_without_ground_truth_or_a_real_choice_are_left_out():
    unreachable = choice([1.0, 2.0], [3.0, float("inf")], None, [0.1, 0.2], [0, 1], 0)
    single = choice([1.0], [3.0], [1.0], [0.1], [0], 0)
    unknown = dataclasses.replace(single, goal_m=None)
    no_reasoner = choice([1.0, 2.0], [3.0, 1.0], None, [0.1, 0.2], [0, 1], 1)
    s = summarise([unreachable, single, unknown, no_reasoner])
    assert s["every frontier"]["nearest"]["n"] == 1
    assert "reasoner" not in s["every frontier"]  # no reasoning: nothing to score
    assert s["candidates"]["utility"] == {"goal_nearest": 1.0, "regret_m": 0.0, "n": 1}


def test_choices_are_scored_by_subtask_position_apart():
    first = dataclasses.replace(choice([1.0, 2.0], [3.0, 1.0], [0.9, 0.1], [0.1, 0.2], [0, 1], 0), position=0)
    later = dataclasses.replace(first, reasoner=[0.1, 0.9], position=3)
    unplaced = dataclasses.replace(first, position=None)
    split = by_position([first, later, unplaced])
    assert split["first subtask"]["every frontier"]["reasoner"] == {"goal_nearest": 0.0, "regret_m": 1.0, "n": 1}
    assert split["later subtasks"]["every frontier"]["reasoner"] == {"goal_nearest": 1.0, "regret_m": 0.0, "n": 1}
    assert by_position([]) == {"first subtask": {"candidates": {}, "every frontier": {}},
                               "later subtasks": {"candidates": {}, "every frontier": {}}}


@pytest.mark.slow
def test_logging_choices_changes_nothing_and_gives_every_frontier_its_distance_to_the_goal():
    cfg = config_for({"split": "train", "agents": 2})
    cfg.policy.step_budget = 80
    episode = generate_episode("train", 0, num_agents=2)
    episode = dataclasses.replace(episode, tasks=list(episode.tasks)[:1])
    plain, _ = run_episode(episode, cfg)
    log: list[FrontierChoice] = []
    logged, _ = run_episode(episode, cfg, choice_log=log)
    assert logged.to_dict() == plain.to_dict()
    assert log and all(c.goal_m is not None and len(c.goal_m) == len(c.distance_m) for c in log)
    assert all(c.reasoner is not None and abs(sum(c.reasoner) - 1.0) < 1e-6 for c in log)
    assert all(c.chosen in c.candidates for c in log)
    assert all(c.position == 0 for c in log)  # the one subtask
    assert any(np.isfinite(c.goal_m).any() for c in log)
