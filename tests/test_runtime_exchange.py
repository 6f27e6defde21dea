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
    team_goal,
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


def test_a_confirmed_goal_travels_the_bus_and_the_best_of_this_subtask_is_adopted():
    frame = MapFrame.from_config(MappingConfig())
    rows, cols = np.mgrid[100:150, 200:250]  # 2500 cells: subsampled to fit the message
    goal = ConfirmedGoal(centroid_world=(1.0, 2.0), centroid_cell=(125, 225), cells=(rows.ravel(), cols.ravel()),
                         score=0.8, n_detections=3)
    shared = shared_goal("ep/2", goal)
    assert shared is not None and len(shared.cells) <= MAX_SHARED_GOAL_CELLS and shared_goal("ep/2", None) is None
    update = MapUpdate.model_validate(map_update(1, 4, np.zeros((3, 8, 8), np.float32), None, 0.05,
                                                 goal=shared).model_dump())
    back = confirmed_goal(update.goal, frame)
    assert back.centroid_world == (1.0, 2.0) and back.n_detections == 3 and back.score == 0.8
    assert set(zip(*back.cells, strict=True)) <= set(zip(rows.ravel(), cols.ravel(), strict=True))
    weaker = shared.model_copy(update={"score": 0.5})
    stale = shared.model_copy(update={"score": 0.99, "task": "ep/1"})  # the previous subtask's
    assert team_goal({0: weaker, 2: shared, 3: stale}, "ep/2", exclude=1) is shared
    assert team_goal({1: shared}, "ep/2", exclude=1) is None  # its own goal is not news to an agent


def test_an_agent_adopts_a_teammates_goal_only_from_the_complete_fusion_of_its_step():
    from goalvlm.agent import NavigationAgent
    from goalvlm.config import GoalVLMConfig
    from goalvlm.messages import FusedMap, Task
    from goalvlm.runtime.settings import RuntimeSettings

    from services.agent.app import AgentService

    cfg = GoalVLMConfig()
    service = AgentService(cfg, RuntimeSettings(), node=None, agent_id=0)
    service.policy = NavigationAgent(cfg, 0)
    service.task = Task(episode_id="ep", index=2, num_subtasks=5, goal_text="sofa", kind="object", category="sofa")
    goal = SharedGoal(task="ep/2", centroid_world=(1.0, 2.0), cells=[(250, 260)], score=0.7, n_detections=2)
    channels = np.zeros((3, 4, 4), np.uint8)

    def fused(complete_seq):
        return FusedMap(version=1, resolution_m=0.05, channel_names=["obstacle", "explored", "visited"],
                        channels=channels, contributors=[0, 1], contributor_seqs={0: 5, 1: 5},
                        complete_seq=complete_seq, goals={1: goal})

    service.fused = fused(None)  # agent 1's update of step 5 is in, but not every live agent's
    service._adopt_team_goal(service._step_fusion(5), "ep/2")
    assert service.policy.projector.confirmed is None
    service.fused = fused(5)
    service._adopt_team_goal(service._step_fusion(5), "ep/2")
    assert service.policy.projector.confirmed.centroid_world == (1.0, 2.0)
    assert service.stats["adopted_goals"] == 1


def test_a_distributed_agent_keeps_the_team_trail_from_the_teammates_poses_in_the_fusion():
    from goalvlm.agent import NavigationAgent
    from goalvlm.config import GoalVLMConfig
    from goalvlm.messages import FusedMap
    from goalvlm.runtime.settings import RuntimeSettings

    from services.agent.app import AgentService

    cfg = GoalVLMConfig()
    service = AgentService(cfg, RuntimeSettings(), node=None, agent_id=0)
    service.policy = NavigationAgent(cfg, 0)
    channels = np.zeros((3, 4, 4), np.uint8)
    for step, teammate_xy in enumerate([(1.0, 2.0), (1.25, 2.0)]):
        fused = FusedMap(version=1, resolution_m=0.05, channel_names=["obstacle", "explored", "visited"],
                         channels=channels, contributors=[0, 1], contributor_seqs={0: step, 1: step},
                         complete_seq=step, agent_poses={0: (-3.0, 0.0, 0.0), 1: (*teammate_xy, 0.0)})
        service._follow_teammates(fused)
    trail = service.policy._team_trail
    frame = service.frame
    for x in (1.0, 1.25):
        assert trail[tuple(int(v) for v in frame.world_to_cell(x, 2.0))]
    assert not trail[tuple(int(v) for v in frame.world_to_cell(-3.0, 0.0))]  # its own pose comes from its trail
    assert trail.sum() == 2
    # a tall cell where the teammate stood no longer hides a goal from this agent (Team's rule, in process)
    tall = np.zeros(frame.shape, bool)
    tall[frame.world_to_cell(1.0, 2.0)] = True
    assert not service.policy._goal_sight_blockers(tall).any()
    service._follow_teammates(None)  # a step without a complete fusion keeps what was seen
    assert service.policy._team_trail.sum() == 2


def test_teammate_claims_are_each_teammates_distance_to_its_own_goal_of_this_subtask():
    from goalvlm.geometry import MapFrame
    from goalvlm.runtime.exchange import teammate_claims

    frame = MapFrame(resolution_m=0.05, size_cells=100)
    goal = SharedGoal(task="ep/2", centroid_world=(0.0, 0.0), cells=[(50, 60)], score=0.7, n_detections=2)
    stale = goal.model_copy(update={"task": "ep/1"})
    poses = {0: (0.025, 0.025, 0.0), 1: (0.025, 0.025, 0.0), 2: (0.0, 0.0, 0.0)}
    claims = teammate_claims({0: goal, 1: goal, 2: stale, 3: goal}, poses, "ep/2", frame, exclude=0)
    # agent 1 stands in cell (50, 50), ten cells from the goal cell; 2's goal is stale, 3 has no pose
    assert list(claims) == [1] and math.isclose(claims[1], 10.0)
