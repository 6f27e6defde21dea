"""SR and SPL against the step budget, cut from one run's subtask records."""

import json

import numpy as np
import pytest
from goalvlm.evaluation.budget import budget_lines, budget_summary
from goalvlm.metrics import (
    BUDGET_EXHAUSTED,
    STOP_CALLED,
    EpisodeResult,
    SubtaskResult,
    aggregate,
    budget_curve,
    budget_steps,
    stop_step,
)


def _subtask(episode: str, position: int, success: bool, stop_at: int | None, spl: float, budget: int = 500,
             recorded: bool = True) -> SubtaskResult:
    reason = STOP_CALLED if stop_at is not None else BUDGET_EXHAUSTED
    steps = stop_at - 1 if stop_at is not None else budget
    extra = {"stop_step": stop_at} if recorded else {}
    return SubtaskResult(episode, position, "mug", "object", success, spl if success else 0.0, 0.5, 3.0, 4.0,
                         steps, reason, extra=extra)


def _synthetic_run(seed: int = 3, episodes: int = 12, budget: int = 500) -> list[EpisodeResult]:
    rng = np.random.default_rng(seed)
    out = []
    for e in range(episodes):
        subtasks = []
        for p in range(int(rng.integers(1, 6))):
            outcome = rng.random()
            stop_at = None if outcome < 0.2 else int(rng.integers(1, budget + 1))
            subtasks.append(_subtask(f"ep{e}", p, stop_at is not None and outcome > 0.35, stop_at,
                                     float(rng.uniform(0.1, 1.0)), budget))
        out.append(EpisodeResult(f"ep{e}", subtasks))
    return out


def test_the_curve_rises_with_the_budget_and_ends_at_the_runs_sr_and_spl():
    run = _synthetic_run()
    subtasks = [s for e in run for s in e.subtasks]
    budgets = budget_steps(500)
    curve = budget_curve(subtasks, budgets)
    srs, spls = [r["SR"] for r in curve], [r["SPL"] for r in curve]
    assert np.all(np.diff(srs) >= 0) and np.all(np.diff(spls) >= 0)
    agg = aggregate(run)
    assert curve[-1]["budget"] == 500
    assert curve[-1]["SR"] == pytest.approx(agg["SR"]) and curve[-1]["SPL"] == pytest.approx(agg["SPL"])
    assert srs[0] < agg["SR"]  # a short budget does cut successes away


def test_a_success_counts_from_the_budget_its_stop_fits_in():
    subtasks = [_subtask("a", 0, True, 120, 0.8), _subtask("b", 0, True, 50, 0.5), _subtask("c", 0, False, 30, 0.0),
                _subtask("d", 0, False, None, 0.0)]
    rows = {r["budget"]: r for r in budget_curve(subtasks, [49, 50, 119, 120])}
    assert rows[49]["SR"] == 0.0 and rows[50]["SR"] == 0.25 and rows[50]["SPL"] == pytest.approx(0.5 / 4)
    assert rows[119]["SR"] == 0.25 and rows[120]["SR"] == 0.5 and rows[120]["SPL"] == pytest.approx(1.3 / 4)


def test_records_without_a_recorded_stop_step_use_the_step_after_the_last_move():
    old = _subtask("a", 0, True, 120, 0.8, recorded=False)
    assert old.steps == 119 and stop_step(old) == 120
    assert stop_step(_subtask("b", 0, False, None, 0.0)) is None
    assert [r["SR"] for r in budget_curve([old], [119, 120])] == [0.0, 1.0]


def test_budgets_are_every_50_steps_and_the_runs_own():
    assert budget_steps(500) == list(range(50, 501, 50))
    assert budget_steps(120) == [50, 100, 120] and budget_steps(30) == [30]
    with pytest.raises(ValueError):
        budget_steps(0)


def test_the_summary_keeps_first_subtasks_apart_and_labels_the_rest_approximate():
    run = _synthetic_run(seed=5)
    subtasks = [s for e in run for s in e.subtasks]
    summary = budget_summary(subtasks, 500)
    first = [s for s in subtasks if s.position == 0]
    assert summary["first_subtasks"][-1]["n"] == len(first) == len(run)
    assert summary["first_subtasks"][-1]["SR"] == pytest.approx(np.mean([s.success for s in first]))
    assert summary["all_subtasks_approximate"][-1]["n"] == len(subtasks)
    json.dumps(summary)  # results.json holds it as it is
    text = "\n".join(budget_lines(summary))
    assert "approximation" in text and "| 500 |" in text and text.count("\n| ") == len(summary["budgets"]) + 1
    assert budget_lines(None) == []
