"""The pure conversions between the policy and the bus messages of the distributed runtime."""

from __future__ import annotations

import math

import numpy as np
from goalvlm.allocation import Proposal
from goalvlm.config import MappingConfig
from goalvlm.frontiers import Frontier
from goalvlm.geometry import MapFrame
from goalvlm.goal_projector import ConfirmedGoal
from goalvlm.messages import AgentState, AssignedFrontier, FrontierUtilities, MapUpdate, SharedGoal
from goalvlm.runtime.exchange import (
    MAX_SHARED_GOAL_CELLS,
    apply_update,
    batch_held_frontiers,
    confirmed_goal,
    map_update,
    match_assignment,
    proposal_from_message,
    shared_goal,
    utilities_message,
)


def _frontier(fid: int, r: int, c: int) -> Frontier:
    return Frontier(frontier_id=fid, cells=np.array([[r, c]]), size=1, centroid=(float(r), float(c)),
                    waypoint=(r, c), distance_m=1.0, priority=0.0)


def _state(aid: int, waypoint: tuple[int, int] | None) -> AgentState:
    return AgentState(agent_id=aid, seq=3, pose=(0.0, 0.0, 0.0), mode="exploring", frontier_id=9, waypoint=waypoint)


def test_map_updates_rebuild_the_agents_map_on_the_broker():
    rng = np.random.default_rng(0)
    maps: dict[int, np.ndarray] = {}
    first = (rng.random((4, 40, 40)) > 0.8).astype(np.float32)
    update = MapUpdate.model_validate(map_update(2, 0, first, None, 0.05).model_dump())
    assert update.full
    np.testing.assert_array_equal(apply_update(maps, update), first)
    second = first.copy()
    second[1, 10:14, 20:22] = 1.0
    delta = map_update(2, 1, second, first, 0.05)
    assert not delta.full and delta.channels.shape[1:] == (4, 2)
    np.testing.assert_array_equal(apply_update(maps, delta), second)
    same = map_update(2, 2, second, second, 0.05)  # nothing changed: an empty window still reports the step
    assert same.window == (0, 0, 0, 0) and same.seq == 2
    np.testing.assert_array_equal(apply_update(maps, same), second)


def test_batch_held_frontiers_come_from_this_steps_requests_not_from_later_states():
    frame = MapFrame.from_config(MappingConfig())
    asking = utilities_message(0, 7, Proposal(0, [_frontier(1, 50, 50)], np.array([0.5])), frame, None)
    keeping = utilities_message(1, 7, None, frame, None, heading=_frontier(4, 80, 20))
    idle = utilities_message(2, 7, None, frame, None)
    # agent 1's state already says step 8 (it acted without waiting): its request of step 7 counts
    states = {1: _state(1, (5, 5)), 3: _state(3, (60, 60)), 4: _state(4, (70, 70))}
    held = batch_held_frontiers({0: asking, 1: keeping, 2: idle}, states, live={0, 1, 2, 3})
    # agent 3 is live but its request is missing: its latest state; agent 4 is not live
    assert [(f.frontier_id, f.waypoint) for f in held] == [(4, (80, 20)), (9, (60, 60))]
    msg = FrontierUtilities.model_validate(keeping.model_dump())
    assert msg.heading_to == (80, 20) and msg.heading_frontier_id == 4 and msg.frontiers == []


def test_an_assignment_maps_back_to_the_agents_own_frontier_or_to_none():
    frame = MapFrame.from_config(MappingConfig())
    proposal = Proposal(0, [_frontier(1, 50, 50), _frontier(2, 100, 30)], np.array([0.2, 0.9]))
    again = proposal_from_message(utilities_message(0, 1, proposal, frame, None))
    assert [f.waypoint for f in again.frontiers] == [(50, 50), (100, 30)]
    np.testing.assert_allclose(again.utilities, [0.2, 0.9])
    exact = match_assignment(proposal, AssignedFrontier(agent_id=0, frontier_id=2, waypoint=(100, 30)))
    assert exact is not None and exact[0].frontier_id == 2 and math.isclose(exact[1], 0.9)
    # a nearby duplicate another agent proposed: head for the broker's waypoint, keep the own frontier id
    near = match_assignment(proposal, AssignedFrontier(agent_id=0, frontier_id=7, waypoint=(53, 54), utility=0.4))
    assert near is not None and near[0].frontier_id == 1 and near[0].waypoint == (53, 54) and near[1] == 0.4
    assert match_assignment(proposal, AssignedFrontier(agent_id=0, frontier_id=3, waypoint=(200, 200))) is None


def test_a_confirmed_goal_travels_the_bus_subsampled_to_fit_the_message():
    frame = MapFrame.from_config(MappingConfig())
    rows, cols = np.mgrid[100:200, 200:300]  # 10000 cells: subsampled to fit the message
    goal = ConfirmedGoal(centroid_world=(1.0, 2.0), centroid_cell=(125, 225), cells=(rows.ravel(), cols.ravel()),
                         score=0.8, n_detections=3)
    shared = shared_goal("ep/2", goal)
    assert shared is not None and len(shared.cells) <= MAX_SHARED_GOAL_CELLS and shared_goal("ep/2", None) is None
    update = MapUpdate.model_validate(map_update(1, 4, np.zeros((3, 8, 8), np.float32), None, 0.05,
                                                 goal=shared).model_dump())
    back = confirmed_goal(update.goal, frame)
    assert back.centroid_world == (1.0, 2.0) and back.n_detections == 3 and back.score == 0.8
    assert set(zip(*back.cells, strict=True)) <= set(zip(rows.ravel(), cols.ravel(), strict=True))


def test_the_team_decision_travels_the_bus_and_tells_each_agent_its_share():
    from goalvlm.config import CoordinationConfig
    from goalvlm.runtime.exchange import agent_claims, agent_orders, orders_message, team_claims
    from goalvlm.team import AgentClaims, decide

    frame = MapFrame(resolution_m=0.05, size_cells=100)
    shared = SharedGoal(task="ep/2", centroid_world=(0.0, 0.0), cells=[(50, 60)], score=0.7, n_detections=2)
    poses = {0: (0.025, 0.025, 0.0), 1: (-1.0, -1.0, 0.0), 2: (1.0, 1.0, 0.0)}
    claims = [agent_claims(0, poses[0], shared, team_claims(AgentClaims(0, poses[0])), frame),
              agent_claims(1, poses[1], None, team_claims(AgentClaims(1, poses[1], exhausted=True)), frame),
              agent_claims(2, poses[2], None, team_claims(AgentClaims(2, poses[2], gave_up=((0.1, 0.0),))), frame)]
    decision = decide(claims, frame, CoordinationConfig(), 0.75, {})
    msg = orders_message(decision, seq=7)
    assert msg.adopt == {1: 0} and msg.hold_approach == [1]  # agent 2 gave this very goal up: not handed back
    orders = [agent_orders(msg, {0: shared}, aid, frame) for aid in (0, 1, 2)]
    assert orders[1].adopt is not None and orders[1].adopt.centroid_world == (0.0, 0.0) and orders[1].hold_approach
    assert orders[0].adopt is None and not orders[0].hold_approach and orders[2].adopt is None
    assert [o.teammates_exhausted for o in orders] == [False, False, False]


def test_the_team_memory_travels_the_bus_and_replicas_are_updated_in_place():
    from goalvlm.memory import MemoryOp, ObjectMemory
    from goalvlm.runtime.exchange import memory_change, memory_entries, memory_op, memory_records
    from goalvlm.team import fold_memory

    class Words:
        def encode(self, texts):
            return np.ones((len(texts), 2), np.float32) / math.sqrt(2)

    team = ObjectMemory(Words())
    replicas = [team.replica(), team.replica()]
    replicas[0].add("sofa", 1.0, 1.0, 0.9, step=1)
    replicas[1].add("sofa", 1.2, 1.0, 0.7, step=1, colour=(10.0, 20.0, 30.0))  # the same sofa
    replicas[1].add("lamp", -2.0, 0.0, 0.8, step=1)
    ops = {i: [memory_op(memory_change(op)) for op in r.take_ops()] for i, r in enumerate(replicas)}
    fold_memory(team, ops)
    assert [(e.label, e.count, e.seen_by) for e in team.entries] == [("sofa", 2, (0, 1)), ("lamp", 1, (1,))]
    lead = replicas[0].entries[0]
    replicas[0].adopt_entries(memory_entries(memory_records(team)), team.next_id)
    assert replicas[0].entries[0] is lead and lead.count == 2 and lead.colour == (10.0, 20.0, 30.0)
    assert [e.entry_id for e in replicas[0].entries] == [e.entry_id for e in team.entries]
    replicas[1].mark_rejected(1)  # a verdict travels too, and never makes an entry of an unknown id
    stale = MemoryOp("reject", entry_id=99)
    fold_memory(team, {1: [memory_op(memory_change(op)) for op in [*replicas[1].take_ops(), stale]]})
    assert team.by_id()[1].rejected and 99 not in team.by_id()


def test_the_broker_folds_memory_changes_step_by_step_then_agent_by_agent_up_to_the_complete_step():
    from goalvlm.memory import MemoryOp, ObjectMemory
    from goalvlm.team import fold_steps

    class Words:
        def encode(self, texts):
            return np.ones((len(texts), 2), np.float32) / math.sqrt(2)

    team = ObjectMemory(Words())
    add = lambda label, x: MemoryOp("add", label, x, 0.0, 0.9)  # noqa: E731
    pending = {1: [(4, [add("lamp", 5.0)]), (5, [add("bed", 9.0)])], 0: [(4, [add("sofa", 1.0)])]}
    folded = fold_steps(team, pending, up_to=4, last_seqs={0: 4, 1: 5})
    assert [e.label for e in team.entries] == ["sofa", "lamp"]  # step 4: agent 0 first, then agent 1
    assert folded == {0: 4, 1: 4} and pending == {0: [], 1: [(5, [add("bed", 9.0)])]}  # step 5 waits
    assert fold_steps(team, pending, up_to=5, last_seqs={0: 5, 1: 5}) == {0: 5, 1: 5}
    assert [e.label for e in team.entries] == ["sofa", "lamp", "bed"]
