import json
import math

import numpy as np
import pytest
from goalvlm.metrics import (
    METRIC_DEFINITIONS,
    EpisodeResult,
    SubtaskResult,
    aggregate,
    bootstrap_ci,
    distances_to_instances,
    dtg_band,
    score_subtask,
    subtask_spl,
    success_from_stop,
    team_dtg,
    team_path_length,
)


def _straight_line(start, end, step=0.25):
    start, end = np.asarray(start, float), np.asarray(end, float)
    n = int(round(np.linalg.norm(end - start) / step))
    return np.linspace(start, end, n + 1)


def _subtask(ep, pos, success, spl=None, dtg=0.5, category="bed", kind="object"):
    return SubtaskResult(
        episode_id=ep, position=pos, category=category, kind=kind, success=success,
        spl=(0.5 if success else 0.0) if spl is None else spl, dtg=dtg, geodesic_start=4.0, path_length=8.0,
        steps=40, stop_reason="stop",
    )


def test_spl_of_optimal_trajectory_is_one():
    # start 5 m from the success region along an open corridor, walk straight to it and stop
    path = _straight_line((0.0, 0.0), (5.0, 0.0))
    length = team_path_length(path)
    assert length == pytest.approx(5.0)
    assert subtask_spl(True, geodesic_start=5.0, path_length=length) == pytest.approx(1.0)


def test_spl_of_detour_is_the_length_ratio():
    # the optimal path is 4 m; the agent goes 3 m up, 4 m across and 3 m down: 10 m
    path = np.concatenate([
        _straight_line((0, 0), (0, 3)), _straight_line((0, 3), (4, 3))[1:], _straight_line((4, 3), (4, 0))[1:],
    ])
    length = team_path_length(path)
    assert length == pytest.approx(10.0)
    assert subtask_spl(True, 4.0, length) == pytest.approx(0.4)
    # a path shorter than the geodesic (cut through the success region's edge) is capped at 1
    assert subtask_spl(True, 4.0, 3.5) == pytest.approx(1.0)


def test_spl_of_failure_is_zero_and_start_inside_region_is_one():
    assert subtask_spl(False, 4.0, 4.0) == 0.0
    assert subtask_spl(True, 0.0, 0.0) == 1.0
    assert subtask_spl(True, 0.0, 2.0) == 0.0  # wandered off and came back: l / max(l, p) = 0
    with pytest.raises(ValueError):
        subtask_spl(True, -1.0, 2.0)
    with pytest.raises(ValueError):
        subtask_spl(True, 1.0, math.nan)


def test_team_path_length_takes_max_displacement_per_step():
    # agent 0: 0.25 forward, turn (0), 0.25 forward; agent 1: turn (0), 0.25 forward, 0.25 forward
    positions = np.array([
        [[0.0, 0.0], [5.0, 5.0]],
        [[0.25, 0.0], [5.0, 5.0]],
        [[0.25, 0.0], [5.0, 5.25]],
        [[0.5, 0.0], [5.0, 5.5]],
    ])
    # per step max: 0.25, 0.25, 0.25 -> 0.75 (the sum over agents would be 1.0)
    assert team_path_length(positions) == pytest.approx(0.75)
    # unequal steps: the larger displacement counts
    positions = np.array([[[0.0, 0.0], [0.0, 0.0]], [[0.1, 0.0], [0.0, 0.3]]])
    assert team_path_length(positions) == pytest.approx(0.3)
    assert team_path_length(np.zeros((1, 3, 2))) == 0.0
    with pytest.raises(ValueError):
        team_path_length(np.zeros((4, 2, 1)))
    with pytest.raises(ValueError):
        team_path_length(np.array([[0.0, 0.0], [np.nan, 1.0]]))


def test_dtg_is_min_across_agents():
    assert team_dtg([3.2, 0.7, 5.0]) == pytest.approx(0.7)
    assert team_dtg([math.inf, 2.0]) == pytest.approx(2.0)
    assert team_dtg([math.inf]) == math.inf
    with pytest.raises(ValueError):
        team_dtg([])
    with pytest.raises(ValueError):
        team_dtg([1.0, math.nan])


def test_success_uses_nearest_surface_point_within_radius():
    fridge = np.array([[2.0, 0.0, 0.5], [2.0, 0.6, 1.5], [2.7, 0.3, 1.0]])  # 3-D surface points
    sofa = np.array([[-3.0, 0.0], [-3.5, 0.0]])
    assert success_from_stop(np.array([1.05, 0.0]), [fridge])  # 0.95 m from the nearest point
    assert not success_from_stop(np.array([0.9, 0.0]), [fridge])  # 1.1 m
    assert success_from_stop(np.array([-2.2, 0.0]), [fridge, sofa])  # any valid instance counts
    # several agents: one within the radius is enough
    assert success_from_stop(np.array([[0.0, 0.0], [1.5, 0.3]]), [fridge])
    assert not success_from_stop(np.array([0.0, 0.0]), [])
    d = distances_to_instances(np.array([0.0, 0.0]), [fridge, sofa, np.zeros((0, 2))])
    assert d.shape == (1, 3)
    assert d[0, 0] == pytest.approx(2.0) and d[0, 1] == pytest.approx(3.0) and d[0, 2] == math.inf
    with pytest.raises(ValueError):
        success_from_stop(np.array([0.0, 0.0]), [fridge], radius=0.0)


def test_score_subtask_computes_path_spl_and_dtg():
    path = np.stack([_straight_line((0, 0), (3, 0)), _straight_line((0, 1), (2, 1))[[0, 1, 2, 3, 4, 5, 6, 7, 8,
                                                                                       8, 8, 8, 8]]], axis=1)
    r = score_subtask(episode_id="e0", position=2, category="sink", kind="object", success=True,
                      geodesic_start=2.4, positions=path, per_agent_dtg=[0.0, 1.2], stop_reason="stop")
    assert r.steps == 12 and r.num_agents == 2
    assert r.path_length == pytest.approx(3.0)
    assert r.spl == pytest.approx(0.8)
    assert r.dtg == 0.0
    with pytest.raises(ValueError):
        score_subtask(episode_id="e0", position=0, category="sink", kind="object", success=False,
                      geodesic_start=2.0, positions=np.zeros((502, 1, 2)), per_agent_dtg=[1.0], stop_reason="budget")
    with pytest.raises(ValueError):  # success needs a STOP
        score_subtask(episode_id="e0", position=0, category="sink", kind="object", success=True,
                      geodesic_start=2.0, positions=np.zeros((3, 1, 2)), per_agent_dtg=[1.0], stop_reason="budget")


def test_dtg_bands():
    assert dtg_band(0.0) == "<1.5m"
    assert dtg_band(1.49) == "<1.5m"
    assert dtg_band(1.5) == "1.5-3m"
    assert dtg_band(2.99) == "1.5-3m"
    assert dtg_band(3.0) == ">3m"
    assert dtg_band(math.inf) == ">3m"


def test_aggregate_breakdowns():
    episodes = [
        EpisodeResult("a", [_subtask("a", 0, True, 1.0), _subtask("a", 1, True, 0.5, category="sofa")]),
        EpisodeResult("b", [_subtask("b", 0, True, 0.8), _subtask("b", 1, False, dtg=1.0, category="sofa"),
                            _subtask("b", 2, False, dtg=2.0, kind="description")]),
        EpisodeResult("c", [_subtask("c", 0, False, dtg=4.0), _subtask("c", 1, False, dtg=math.inf)]),
    ]
    m = aggregate(episodes)
    assert m["num_episodes"] == 3 and m["num_subtasks"] == 7
    assert m["SR"] == pytest.approx(3 / 7)
    assert m["SPL"] == pytest.approx(2.3 / 7)
    assert m["DTG"] == pytest.approx((0.5 * 3 + 1.0 + 2.0 + 4.0) / 6)
    assert m["DTG_unreachable"] == 1
    assert m["per_category"]["sofa"] == {"n": 2, "SR": 0.5, "SPL": 0.25}
    assert m["per_category"]["bed"]["n"] == 5
    assert m["per_kind"]["description"]["SR"] == 0.0
    assert [p["position"] for p in m["by_position"]] == [0, 1, 2]
    assert m["by_position"][0]["SR"] == pytest.approx(2 / 3)
    assert m["by_position"][1]["SR"] == pytest.approx(1 / 3)
    cats = m["episode_categories"]
    assert (cats["perfect"]["count"], cats["partial"]["count"], cats["failure"]["count"]) == (1, 1, 1)
    assert m["episode_success"] == pytest.approx(1 / 3)
    bands = m["failure_dtg_bands"]
    assert (bands["<1.5m"]["count"], bands["1.5-3m"]["count"], bands[">3m"]["count"]) == (1, 1, 2)
    assert bands[">3m"]["fraction"] == pytest.approx(0.5)
    lo, hi = m["SR_ci95"]
    assert lo <= m["SR"] <= hi
    assert set(METRIC_DEFINITIONS) <= set(m["definitions"])
    json.dumps(m, allow_nan=False)  # strict JSON
    with pytest.raises(ValueError):
        aggregate([])
    lost = aggregate([EpisodeResult("d", [_subtask("d", 0, False, dtg=math.inf)])])
    assert lost["DTG"] is None and lost["DTG_unreachable"] == 1
    json.dumps(lost, allow_nan=False)


def test_bootstrap_ci_contains_mean_and_is_deterministic():
    rng = np.random.default_rng(3)
    values = (rng.random(200) < 0.6).astype(float)
    ci = bootstrap_ci(values, n=2000, seed=0)
    assert ci == bootstrap_ci(values, n=2000, seed=0)
    assert ci != bootstrap_ci(values, n=2000, seed=1)
    lo, hi = ci
    assert lo < values.mean() < hi
    # about +- 1.96 * sqrt(p (1 - p) / n) for a proportion
    half = 1.96 * math.sqrt(0.6 * 0.4 / 200)
    assert hi - lo == pytest.approx(2 * half, rel=0.2)
    groups = np.repeat(np.arange(40), 5)
    glo, ghi = bootstrap_ci(values, groups=groups, seed=0)
    assert glo < values.mean() < ghi
    assert bootstrap_ci([0.7, 0.7, 0.7]) == pytest.approx((0.7, 0.7))
    with pytest.raises(ValueError):
        bootstrap_ci([])
    with pytest.raises(ValueError):
        bootstrap_ci([1.0, 0.0], groups=[0])


def test_results_round_trip():
    ep = EpisodeResult("a", [_subtask("a", 0, True, 1.0)], scene="house_3", num_agents=2, seed=7)
    back = EpisodeResult.from_dict(json.loads(json.dumps(ep.to_dict())))
    assert back == ep
    with pytest.raises(ValueError):
        EpisodeResult("b", [_subtask("a", 0, True)])
    with pytest.raises(ValueError):
        SubtaskResult.from_dict({**_subtask("a", 0, True).to_dict(), "bogus": 1})


def test_path_overhead_measures_teammates_walking_at_different_times():
    from goalvlm.metrics import path_overhead, score_subtask

    def subtask(moves_a, moves_b):
        pos = np.zeros((len(moves_a) + 1, 2, 2))
        pos[1:, 0, 0] = np.cumsum(moves_a)
        pos[1:, 1, 1] = np.cumsum(moves_b)
        return score_subtask(episode_id="e", position=0, category="sofa", kind="object", success=True,
                             geodesic_start=1.0, positions=pos, per_agent_dtg=[0.0, 1.0], stop_reason="stop")

    together = subtask([0.25, 0.25, 0.0], [0.25, 0.25, 0.0])  # both walk in the same steps
    apart = subtask([0.25, 0.25, 0.0, 0.0], [0.0, 0.0, 0.25, 0.25])  # one walks while the other turns
    assert together.agent_paths == pytest.approx([0.5, 0.5]) and together.path_length == pytest.approx(0.5)
    assert path_overhead([together]) == pytest.approx(1.0)
    assert path_overhead([apart]) == pytest.approx(2.0)
    assert path_overhead([together, apart]) == pytest.approx(1.5 / 1.0)
    assert path_overhead([subtask([0.0], [0.0])]) is None  # nobody walked
