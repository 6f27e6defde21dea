"""The agent policy end to end on an analytic two-room world (no simulator, no servers)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from goalvlm.actions import Action
from goalvlm.agent import AgentObservation, Mode, NavigationAgent
from goalvlm.agent.scorers import Situation
from goalvlm.config import GoalVLMConfig
from goalvlm.geometry import CameraIntrinsics
from goalvlm.perception import BackendUnavailable, Detection
from goalvlm.synthetic import Box, render_depth, room_boxes
from goalvlm.team import AgentOrders, Team, decide

GOAL = Box(0.15, 1.3, 0.75, 1.9, 0.0, 1.6)  # the "refrigerator", behind the dividing wall


def world_boxes() -> list[Box]:
    walls = room_boxes(-3.0, -2.0, 3.0, 2.0)
    # a dividing wall at x = 0 with a 1.0 m door between y = -0.5 and 0.5
    walls += [Box(-0.05, -2.0, 0.05, -0.5), Box(-0.05, 0.5, 0.05, 2.0)]
    return walls + [GOAL]


class BoxWorld:
    """Kinematics for the test: discrete actions, a blocked forward step does not move."""

    def __init__(self, cfg: GoalVLMConfig, poses: list[tuple[float, float, float]]):
        self.cfg = cfg
        self.poses = list(poses)
        self.boxes = world_boxes()
        self.intr = CameraIntrinsics.from_config(cfg.camera)

    def free(self, x: float, y: float) -> bool:
        r = self.cfg.planning.agent_radius_m
        return all(not (b.lo[0] - r < x < b.hi[0] + r and b.lo[1] - r < y < b.hi[1] + r) for b in self.boxes)

    def observe(self, i: int) -> tuple[AgentObservation, np.ndarray]:
        depth, ids = render_depth(self.intr, self.poses[i], self.cfg.camera.height_m, self.boxes)
        rgb = np.zeros((*depth.shape, 3), np.uint8)
        return AgentObservation(rgb=rgb, depth=depth, pose=self.poses[i], intrinsics=self.intr), ids

    def step(self, i: int, action: Action) -> None:
        x, y, th = self.poses[i]
        if action == Action.FORWARD:
            nx, ny = x + 0.25 * math.cos(th), y + 0.25 * math.sin(th)
            if all(self.free(x + f * (nx - x), y + f * (ny - y)) for f in (0.5, 1.0)):
                x, y = nx, ny
        elif action.is_turn:
            deg = 30.0 if action in (Action.TURN_LEFT, Action.TURN_RIGHT) else 10.0
            th = th + action.turn_sign() * math.radians(deg)
        self.poses[i] = (x, y, th)


class GoalBoxDetector:
    """Ground-truth detection of the goal box (instance id len(boxes)) -- the policy's detector input."""

    name = "test-oracle"

    def __init__(self, goal_id: int, label: str = "refrigerator"):
        self.goal_id = goal_id
        self.label = label
        self.ids: np.ndarray | None = None
        self.calls = 0

    def detect(self, rgb, prompts, threshold=0.3, ground_truth=None):
        self.calls += 1
        mask = self.ids == self.goal_id
        if self.label not in prompts or mask.sum() < 15:
            return []
        rows, cols = np.nonzero(mask)
        box = (int(cols.min()), int(rows.min()), int(cols.max()) + 1, int(rows.max()) + 1)
        return [Detection(prompt=self.label, score=0.9, box=box, mask=mask)]


class DownDetector:
    name = "down"

    def detect(self, *args, **kwargs):
        raise BackendUnavailable("detector server unreachable")


def small_cfg(policy: str = "nearest-frontier") -> GoalVLMConfig:
    cfg = GoalVLMConfig()
    cfg.mapping.map_size_cells = 200  # 10 m: enough for the 6 x 4 m world, fast
    cfg.policy.name = policy
    return cfg


def run(cfg: GoalVLMConfig, n_agents: int, detector_factory, max_steps: int = 300):
    starts = [(-2.0, -1.0 + 0.6 * i, 0.0) for i in range(n_agents)]
    world = BoxWorld(cfg, starts)
    detectors = [detector_factory() for _ in range(n_agents)]
    agents = [NavigationAgent(cfg, i, detector=detectors[i]) for i in range(n_agents)]
    team = Team(agents)
    team.start_subtask("refrigerator")
    for step in range(max_steps):
        observations = []
        for i, det in enumerate(detectors):
            obs, ids = world.observe(i)
            obs.step = step
            if isinstance(det, GoalBoxDetector):
                det.ids = ids
            observations.append(obs)
        actions = team.step(observations)
        if Action.STOP in actions:
            return world, agents, step, actions.index(Action.STOP)
        for i, a in enumerate(actions):
            world.step(i, a)
    return world, agents, max_steps, None


def observe_all(world: BoxWorld, detectors: list[GoalBoxDetector]) -> list[AgentObservation]:
    """One observation per agent, each oracle detector told what its agent's pixels show."""
    observations = []
    for i, det in enumerate(detectors):
        obs, det.ids = world.observe(i)
        observations.append(obs)
    return observations


def dist_to_goal(x: float, y: float) -> float:
    dx = max(GOAL.lo[0] - x, 0.0, x - GOAL.hi[0])
    dy = max(GOAL.lo[1] - y, 0.0, y - GOAL.hi[1])
    return math.hypot(dx, dy)


def test_single_agent_finds_goal_in_other_room_and_stops_within_success_radius():
    cfg = small_cfg()
    goal_id = len(world_boxes())
    world, agents, steps, stopper = run(cfg, 1, lambda: GoalBoxDetector(goal_id))
    assert stopper == 0, f"no STOP within the budget ({agents[0].state.why})"
    x, y, _ = world.poses[0]
    assert dist_to_goal(x, y) <= cfg.goal.success_radius_m
    assert x > 0.0  # it went through the door
    assert agents[0].state.mode == Mode.STOP and agents[0].state.goal_source == "detector"


def test_two_agents_share_the_goal_and_one_stops():
    cfg = small_cfg()
    goal_id = len(world_boxes())
    world, agents, steps, stopper = run(cfg, 2, lambda: GoalBoxDetector(goal_id))
    assert stopper is not None
    x, y, _ = world.poses[stopper]
    assert dist_to_goal(x, y) <= cfg.goal.success_radius_m
    # agents are independent objects: no shared planner, controller or map state
    assert agents[0].map.grid is not agents[1].map.grid
    assert agents[0].controller.collision is not agents[1].controller.collision
    assert agents[0].state is not agents[1].state


def test_detector_down_degrades_and_keeps_exploring():
    cfg = small_cfg()
    world, agents, steps, stopper = run(cfg, 1, DownDetector, max_steps=40)
    assert stopper is None
    assert "detector" in agents[0].state.degraded
    assert agents[0].state.mode == Mode.EXPLORE
    # it explored: the map grew well beyond the first view
    assert agents[0].map.explored_mask().sum() > 1500
    assert world.poses[0][:2] != (-2.0, -1.0)


def test_goal_requires_two_consistent_detections():
    cfg = small_cfg()
    goal_id = len(world_boxes())
    world = BoxWorld(cfg, [(2.0, 1.6, math.pi)])  # already facing the goal
    det = GoalBoxDetector(goal_id)
    agent = NavigationAgent(cfg, 0, detector=det)
    agent.start_subtask("refrigerator")
    obs, det.ids = world.observe(0)
    agent.perceive(obs)
    assert agent.projector.confirmed is None
    obs, det.ids = world.observe(0)
    agent.perceive(obs)
    assert agent.projector.confirmed is not None
    gx, gy = agent.projector.confirmed.centroid_world
    assert 0.05 < gx < 0.85 and 1.2 < gy < 2.0


def test_unknown_policy_is_refused():
    cfg = small_cfg("frontier-magic")
    with pytest.raises(ValueError, match="unknown policy"):
        NavigationAgent(cfg)


class DescribedGoalDetector(GoalBoxDetector):
    """Scores the goal box for a description and for its head noun, like an open-vocabulary detector."""

    def __init__(self, goal_id: int, description_score: float, head_score: float = 0.9):
        super().__init__(goal_id)
        self.description_score, self.head_score = description_score, head_score
        self.prompts: list[str] = []

    def detect(self, rgb, prompts, threshold=0.3, ground_truth=None):
        self.prompts = list(prompts)
        mask = self.ids == self.goal_id
        rows, cols = np.nonzero(mask)
        box = (int(cols.min()), int(rows.min()), int(cols.max()) + 1, int(rows.max()) + 1)
        scores = {DESCRIPTION: self.description_score, "refrigerator": self.head_score}
        return [Detection(prompt=p, score=scores[p], box=box, mask=mask) for p in prompts if p in scores]


DESCRIPTION = "the large silver refrigerator next to the window in the kitchen"


@pytest.mark.parametrize("description_score, confirmed", [(0.89, True), (0.80, False)])
def test_a_description_goal_counts_only_where_its_attributes_fit(description_score, confirmed):
    """Another refrigerator scores lower for the description than for "refrigerator" on the same mask."""
    cfg = small_cfg()
    world = BoxWorld(cfg, [(2.0, 1.6, math.pi)])
    det = DescribedGoalDetector(len(world_boxes()), description_score)
    agent = NavigationAgent(cfg, 0, detector=det)
    agent.start_subtask(DESCRIPTION)
    for _ in range(3):
        obs, det.ids = world.observe(0)
        agent.perceive(obs)
    assert det.prompts[:2] == [DESCRIPTION, "refrigerator"] and det.prompts.count("refrigerator") == 1
    assert (agent.projector.confirmed is not None) == confirmed
    if not confirmed:
        assert agent.state.goal_rejections == {"attributes do not fit": 3}
    # a bare category goal has no head noun to check: only the goal and the landmarks are prompted
    agent.start_subtask("refrigerator")
    obs, det.ids = world.observe(0)
    agent.perceive(obs)
    assert det.prompts == ["refrigerator", *[p for p in cfg.policy.landmark_vocabulary if p != "refrigerator"]]


def test_a_goal_detection_that_another_landmark_explains_better_is_dropped():
    """Asked for a bathroom sink, the agent sees a kitchen sink: "kitchen sink" scores the mask higher."""
    cfg = small_cfg()
    cfg.policy.landmark_vocabulary = ["kitchen sink", "sink"]
    world = BoxWorld(cfg, [(2.0, 1.6, math.pi)])

    class SinkDetector(GoalBoxDetector):
        scores = {"bathroom sink": 0.7, "kitchen sink": 0.95, "sink": 0.97}

        def detect(self, rgb, prompts, threshold=0.3, ground_truth=None):
            mask = self.ids == self.goal_id
            return [Detection(prompt=p, score=self.scores[p], box=(0, 0, 1, 1), mask=mask) for p in prompts]

    det = SinkDetector(len(world_boxes()))
    agent = NavigationAgent(cfg, 0, detector=det)
    agent.start_subtask("bathroom sink")
    for _ in range(3):
        obs, det.ids = world.observe(0)
        agent.perceive(obs)
    # "sink" is a broader name of the goal, not a rival; "kitchen sink" is one
    assert agent.projector.confirmed is None
    assert agent.state.goal_rejections == {"looks more like kitchen sink": 3}
    SinkDetector.scores = {"bathroom sink": 0.9, "kitchen sink": 0.95, "sink": 0.97}  # 0.95 x 0.9 < 0.9
    agent.start_subtask("bathroom sink")
    for _ in range(3):
        obs, det.ids = world.observe(0)
        agent.perceive(obs)
    assert agent.projector.confirmed is not None


@pytest.mark.parametrize("goal_score, door_score, reject, confirmed", [
    (0.75, 0.97, True, False),  # a plain door: a fair "glass door", a far better "door"
    (0.90, 0.70, True, True),  # the glass door itself
    (0.75, 0.97, False, True),  # the check switched off: the plain door passes
    (0.88, 0.97, True, True),  # 0.97 x 0.9 < 0.88: not clearly more of a plain door
])
def test_a_compound_goal_is_refused_where_its_broader_name_fits_the_mask_clearly_better(
        goal_score, door_score, reject, confirmed):
    cfg = small_cfg()
    cfg.goal.reject_broader_name = reject
    cfg.policy.landmark_vocabulary = ["sofa"]
    world = BoxWorld(cfg, [(2.0, 1.6, math.pi)])

    class DoorDetector(GoalBoxDetector):
        def detect(self, rgb, prompts, threshold=0.3, ground_truth=None):
            self.asked = list(prompts)
            scores = {"glass door": goal_score, "door": door_score}
            return [Detection(prompt=p, score=scores[p], box=(0, 0, 1, 1), mask=self.ids == self.goal_id)
                    for p in prompts if p in scores]

    from goalvlm.memory import ObjectMemory

    det = DoorDetector(len(world_boxes()))
    memory = ObjectMemory(ExactWords(), match_threshold=0.99)
    agent = NavigationAgent(cfg, 0, detector=det, memory=memory)
    agent.start_subtask("glass door")
    for _ in range(3):
        obs, det.ids = world.observe(0)
        agent.perceive(obs)
    assert ("door" in det.asked) == reject
    # asked to check the goal only: "door" is no label of the vocabulary, so it is not remembered
    assert "door" not in {e.label for e in memory.entries}
    assert (agent.projector.confirmed is not None) == confirmed
    assert agent.state.goal_rejections == ({"a plain door": 3} if not confirmed else {})
    # a one-word goal has no broader name
    agent.start_subtask("sofa")
    obs, det.ids = world.observe(0)
    agent.perceive(obs)
    assert det.asked == ["sofa"]


def test_landmarks_asked_every_kth_step_and_wherever_the_goal_is_detected():
    """landmark_every_steps=3: the vocabulary on steps 1, 4, 7; a goal detection in between brings it back for
    that frame, so the goal is still checked against its competitors."""
    cfg = small_cfg()
    cfg.policy.landmark_vocabulary = ["kitchen sink", "sofa"]
    cfg.policy.landmark_every_steps = 3
    world = BoxWorld(cfg, [(2.0, 1.6, math.pi)])

    class RecordingDetector(GoalBoxDetector):
        goal_in_view = False

        def __init__(self, goal_id):
            super().__init__(goal_id)
            self.asked: list[list[str]] = []

        def detect(self, rgb, prompts, threshold=0.3, ground_truth=None):
            self.asked.append(list(prompts))
            scores = {"bathroom sink": 0.7 if self.goal_in_view else 0.0, "sink": 0.0, "kitchen sink": 0.95,
                      "sofa": 0.9}
            return [Detection(prompt=p, score=scores[p], box=(0, 0, 1, 1), mask=self.ids == self.goal_id)
                    for p in prompts if scores[p] >= threshold]

    det = RecordingDetector(len(world_boxes()))
    agent = NavigationAgent(cfg, 0, detector=det)
    agent.start_subtask("bathroom sink")
    for step in range(1, 8):
        det.goal_in_view = step == 5
        obs, det.ids = world.observe(0)
        agent.perceive(obs)
        if step in (1, 4, 7):
            assert det.asked == [["bathroom sink", "sink", "kitchen sink", "sofa"]], step
            assert agent.perception.visible_labels == ["kitchen sink", "sofa"]
        elif step == 5:
            assert det.asked == [["bathroom sink", "sink"], ["kitchen sink", "sofa"]]
        else:
            assert det.asked == [["bathroom sink", "sink"]], step  # the goal's broader name goes with it
            assert agent.perception.visible_labels == ["kitchen sink", "sofa"]  # the last step's labels stand
        det.asked.clear()
    # the one goal detection met its competitor on the same mask
    assert agent.state.goal_rejections == {"looks more like kitchen sink": 1}


def test_every_subtask_starts_with_a_look_around_that_a_sighting_cuts_short():
    cfg = small_cfg()
    world = BoxWorld(cfg, [(-2.0, -1.0, 0.0)])  # the goal is in the other room: nothing to see
    detector = GoalBoxDetector(len(world_boxes()))
    agent = NavigationAgent(cfg, 0, detector=detector)
    detector.ids = world.observe(0)[1]
    agent.start_subtask("refrigerator")
    actions = []
    for _ in range(cfg.policy.start_scan_turns + 1):
        obs, detector.ids = world.observe(0)
        agent.perceive(obs)
        actions.append(agent.act())
        world.step(0, actions[-1])
    assert actions[:-1] == [Action.TURN_LEFT] * cfg.policy.start_scan_turns
    assert actions[-1] != Action.TURN_LEFT or agent.state.why != "looking around before moving"
    # facing the goal from the start: two detections confirm it and the approach begins mid-scan
    world = BoxWorld(cfg, [(2.0, 1.6, math.pi)])
    detector = GoalBoxDetector(len(world_boxes()))
    agent = NavigationAgent(cfg, 0, detector=detector)
    agent.start_subtask("refrigerator")
    for _ in range(3):
        obs, detector.ids = world.observe(0)
        agent.perceive(obs)
        agent.act()
    assert agent.projector.confirmed is not None and agent.state.why != "looking around before moving"


def test_a_description_seen_without_its_head_noun_is_walked_up_to_once_then_left():
    """"the ... refrigerator next to the window": the detector answers the description on a mask but never
    "refrigerator" -- the agent walks up to that place, looks around, and does not come back to it."""
    cfg = small_cfg("goalvlm")
    cfg.policy.start_scan_turns = 0
    world = BoxWorld(cfg, [(2.2, -1.2, math.pi / 2)])  # right room, the goal box ~2.8 m ahead-left
    class DescriptionOnly(DescribedGoalDetector):
        def detect(self, rgb, prompts, threshold=0.3, ground_truth=None):
            if (self.ids == self.goal_id).sum() < 15:
                return []
            return [d for d in super().detect(rgb, prompts, threshold, ground_truth) if d.score >= threshold]

    det = DescriptionOnly(len(world_boxes()), description_score=0.8, head_score=0.0)
    agent = NavigationAgent(cfg, 0, detector=det)
    agent.start_subtask(DESCRIPTION)
    sources, closest = [], math.inf
    for _ in range(120):
        obs, det.ids = world.observe(0)
        agent.perceive(obs)
        action = agent.act()
        sources.append(agent.state.goal_source)
        if agent.state.goal_source == "inspect":
            closest = min(closest, dist_to_goal(*world.poses[0][:2]))
        world.step(0, action)
    assert agent.projector.confirmed is None  # never the goal itself: its head noun was never detected
    assert "inspect" in sources
    assert closest <= cfg.policy.inspect_radius_m + 0.3
    assert agent.state.inspections == 1  # looked at once, then left for good
    assert agent.leads.inspect is None and len(agent.leads.inspected) == 1
    assert agent.state.goal_rejections["head noun not detected"] > 0


def test_once_the_goal_is_confirmed_only_the_nearest_agent_walks_to_it():
    from goalvlm.team import approacher, goal_distance_cells

    assert approacher({0: 5.0, 1: 3.0, 2: 3.0}) == 1  # nearest, lowest id on ties
    assert approacher({0: math.inf}) is None and approacher({}) is None
    assert goal_distance_cells((0.5, 0.5), (np.array([0, 3]), np.array([4, 0]))) == pytest.approx(3.0)

    def walk(single: bool):
        cfg = small_cfg()
        cfg.coordination.single_approacher = single
        goal_id = len(world_boxes())
        world = BoxWorld(cfg, [(2.2, -1.4, math.pi / 2), (-2.0, -1.0, 0.0)])  # agent 0 near the goal
        detectors = [GoalBoxDetector(goal_id) for _ in range(2)]
        team = Team([NavigationAgent(cfg, i, detector=detectors[i]) for i in range(2)])
        team.start_subtask("refrigerator")
        moved_while_held = 0
        for _ in range(300):
            actions = team.step(observe_all(world, detectors))
            if Action.STOP in actions:
                break
            both = all(a.projector.confirmed is not None for a in team.agents)
            moved_while_held += both and actions[1] == Action.FORWARD
            for i, a in enumerate(actions):
                world.step(i, a)
        return actions.index(Action.STOP) if Action.STOP in actions else None, moved_while_held, team

    stopper, far_moves, team = walk(True)
    assert stopper == 0 and far_moves == 0  # the far agent held the shared goal but stayed put
    assert "teammate is nearer" in team.agents[1].state.why
    _, far_moves_without, _ = walk(False)
    assert far_moves_without > 0  # without the rule both walk to it


def test_a_goal_found_before_walking_is_stopped_at_within_the_early_stop_radius():
    goal_id = len(world_boxes())

    def approach(start: tuple[float, float, float], early_radius: float) -> tuple[float, float]:
        cfg = small_cfg()
        cfg.planning.early_stop_radius_m = early_radius
        cfg.policy.start_scan_turns = 0
        world = BoxWorld(cfg, [start])
        det = GoalBoxDetector(goal_id)
        agent = NavigationAgent(cfg, 0, detector=det)
        agent.start_subtask("refrigerator")
        for _ in range(120):
            obs, det.ids = world.observe(0)
            agent.perceive(obs)
            action = agent.act()
            if action == Action.STOP:
                return dist_to_goal(*world.poses[0][:2]), agent.subtask_path_m
            world.step(0, action)
        raise AssertionError(f"no STOP ({agent.state.why})")

    near = (0.45, 0.5, math.pi / 2)  # 0.8 m in front of the goal, facing it
    d, walked = approach(near, 0.9)
    assert walked == 0.0 and d == pytest.approx(0.8)  # inside the 1 m success radius: no step is worth it
    d, walked = approach(near, 0.7)
    assert walked > 0.0 and d <= 0.7 + 0.05  # with the plain stop radius it walks up first
    cfg = small_cfg()
    cfg.planning.early_stop_radius_m = 0.9
    world, agents, _, stopper = run(cfg, 1, lambda: GoalBoxDetector(goal_id))  # from the other room
    assert stopper == 0 and agents[0].subtask_path_m > cfg.planning.early_stop_path_m
    assert dist_to_goal(*world.poses[0][:2]) <= 0.8  # after 1 m walked the plain stop radius (0.7) holds, not 0.9


def test_an_agent_that_could_not_reach_the_shared_goal_hands_it_to_the_teammate_holding_it():
    from goalvlm.goal_projector import ConfirmedGoal

    cfg = small_cfg()
    world = BoxWorld(cfg, [(-2.0, 1.5, 0.0), (-2.0, -1.5, 0.0)])
    team = Team([NavigationAgent(cfg, i) for i in range(2)])
    team.start_subtask("refrigerator")
    team.step([world.observe(i)[0] for i in range(2)])
    far, near = team.agents
    frame = far.frame
    gx, gy = 0.45, -1.6  # nearer agent 1
    r, c = frame.world_to_cell(gx, gy)
    goal = ConfirmedGoal(centroid_world=(gx, gy), centroid_cell=(int(r), int(c)),
                         cells=(np.array([int(r)]), np.array([int(c)])), score=0.9, n_detections=2)
    far.follow(AgentOrders(adopt=goal))

    def decide_and_follow():
        decision = decide([a.claims() for a in team.agents], frame, cfg.coordination,
                          cfg.goal.same_place_radius_m, {})
        for a in team.agents:
            a.follow(decision.for_agent(a.agent_id))

    decide_and_follow()
    assert near.confirmed_goal is not None and far.orders.hold_approach and not near.orders.hold_approach

    near.approach.abandoned.append((gx + 0.3, gy))  # it got no closer to it (the same place): dropped
    near.projector.reset()
    assert near.gave_up_on(goal)
    decide_and_follow()
    assert near.confirmed_goal is None  # not adopted again
    assert not far.orders.hold_approach  # the agent holding it walks there now
    team.start_subtask("refrigerator")
    assert not near.gave_up_on(goal)  # a new subtask forgets it


@pytest.mark.parametrize("refuse_within_m", [None, 1.5, 2.5])
def test_an_agent_that_gets_no_closer_to_its_goal_drops_it_and_remembers_giving_up(refuse_within_m):
    from goalvlm.goal_projector import ConfirmedGoal

    cfg = small_cfg()
    cfg.policy.refuse_abandoned_within_m = refuse_within_m
    world = BoxWorld(cfg, [(-2.0, -1.0, 0.0)])
    agent = NavigationAgent(cfg, 0)
    agent.start_subtask("refrigerator")
    agent.scan.cancel()
    r, c = agent.frame.world_to_cell(-2.0, 1.0)
    goal = ConfirmedGoal(centroid_world=(-2.0, 1.0), centroid_cell=(int(r), int(c)),
                         cells=(np.array([int(r)]), np.array([int(c)])), score=0.9, n_detections=2)
    agent.projector.adopt(goal)
    held = []
    for _ in range(cfg.policy.approach_stall_steps + 5):  # its actions are never carried out: it is stuck
        agent.perceive(world.observe(0)[0])
        agent.act()
        held.append(agent.projector.confirmed is not None)
    assert all(held[:cfg.policy.approach_stall_steps]) and not held[-1]
    assert agent.gave_up_on(goal)
    # stuck 2 m from it: its own sightings are refused only where that is within the configured distance
    assert agent.approach.refused_here(goal.centroid_world, cfg.goal.same_place_radius_m) == (refuse_within_m == 2.5)


@pytest.mark.parametrize("refuse", [True, False])
def test_a_goal_dropped_for_a_stalled_approach_near_it_is_not_confirmed_again_by_the_same_agent(refuse):
    cfg = small_cfg()
    goal_id = len(world_boxes())
    world = BoxWorld(cfg, [(2.0, 1.6, math.pi)])  # facing the goal
    det = GoalBoxDetector(goal_id)
    agent = NavigationAgent(cfg, 0, detector=det)
    agent.start_subtask("refrigerator")
    agent.approach.abandoned.append((0.5, 1.5))  # where it gave the goal up earlier in this subtask
    if refuse:
        agent.approach.refused.append((0.5, 1.5))  # ... stuck next to it (refuse_abandoned_within_m)
    for _ in range(4):
        obs, det.ids = world.observe(0)
        agent.perceive(obs)
    if refuse:
        assert agent.projector.confirmed is None
        assert agent.state.goal_rejections["dropped here"] == 4
        assert agent.state.goal_detections == 4
    else:
        assert agent.projector.confirmed is not None
    # with the goal dropped somewhere else, the same sightings confirm it
    agent.approach.refused[:] = [(-2.0, -1.5)]
    for _ in range(2):
        obs, det.ids = world.observe(0)
        agent.perceive(obs)
    assert agent.projector.confirmed is not None


def test_the_goal_wall_check_ignores_tall_cells_where_an_agent_has_stood():
    cfg = small_cfg()
    agent = NavigationAgent(cfg, 0)
    tall = np.zeros(agent.frame.shape, bool)
    stood = agent.frame.world_to_cell(1.0, 0.0)
    wall = agent.frame.world_to_cell(2.5, 0.0)
    agent.trail[int(stood[0]), int(stood[1])] = True
    for r, c in (stood, wall):
        tall[int(r) - 2:int(r) + 3, int(c) - 2:int(c) + 3] = True  # a body-sized blob on each
    blockers = agent.sight_blockers(tall)
    assert not blockers[int(stood[0]) - 2:int(stood[0]) + 3, int(stood[1]) - 2:int(stood[1]) + 3].any()
    assert blockers[int(wall[0]) - 2:int(wall[0]) + 3, int(wall[1]) - 2:int(wall[1]) + 3].all()
    cfg.goal.wall_check_skips_trails = False
    assert np.array_equal(agent.sight_blockers(tall), tall)


def test_a_single_sighting_in_the_look_around_is_looked_at_again_until_confirmed():
    # from here the goal crosses the 42-degree view in one frame of the 30-degree look-around: without a
    # second look the two detections a confirmation needs never come in a row
    goal_id = len(world_boxes())

    def scan(glance_turns: int) -> tuple[bool, list[Action]]:
        cfg = small_cfg()
        cfg.policy.glance_turns = glance_turns
        world = BoxWorld(cfg, [(2.6, -1.8, 0.0)])
        det = GoalBoxDetector(goal_id)
        agent = NavigationAgent(cfg, 0, detector=det)
        agent.start_subtask("refrigerator")
        actions = []
        for _ in range(cfg.policy.start_scan_turns + 2):
            obs, det.ids = world.observe(0)
            agent.perceive(obs)
            if agent.projector.confirmed is not None:
                return True, actions
            actions.append(agent.act())
            world.step(0, actions[-1])
        return False, actions

    confirmed, actions = scan(1)
    assert confirmed and actions[-1] in (Action.TURN_LEFT_S, Action.TURN_RIGHT_S)  # the second look
    assert not any(a == Action.FORWARD for a in actions)  # found without a step
    confirmed, actions = scan(0)
    assert not confirmed


class ExactWords:
    """A text encoder under which identical texts match and nothing else does."""

    def __init__(self):
        self.index: dict[str, int] = {}

    def encode(self, texts):
        out = np.zeros((len(texts), 16), np.float32)
        for k, t in enumerate(texts):
            out[k, self.index.setdefault(t, len(self.index))] = 1.0
        return out


def test_a_memory_lead_a_teammate_already_rejected_is_dropped_not_walked_to():
    from goalvlm.memory import ObjectMemory

    cfg = small_cfg()
    memory = ObjectMemory(ExactWords(), match_threshold=0.99)
    entry = memory.add("refrigerator", 2.5, 1.5, 0.9)
    world = BoxWorld(cfg, [(-2.0, -1.0, 0.0), (-2.0, -0.4, 0.0)])
    agents = [NavigationAgent(cfg, i, memory=memory) for i in range(2)]
    for agent in agents:
        agent.start_subtask("refrigerator")
        agent.scan.cancel()
    assert all(agent.lead is entry for agent in agents)
    agents[0].perceive(world.observe(0)[0])
    agents[0].act()
    assert agents[0].lead is entry and agents[0].state.mode == Mode.APPROACH
    memory.mark_rejected(entry)  # what agent 1 does after looking around there without finding the goal
    agents[0].perceive(world.observe(0)[0])
    agents[0].act()
    assert agents[0].lead is None and agents[0].state.mode == Mode.EXPLORE
    assert agents[0].state.memory_rejections == 0  # its teammate's rejection, not counted twice


@pytest.mark.parametrize("single", [True, False])
def test_only_the_agent_nearest_a_remembered_instance_walks_to_it(single):
    from goalvlm.memory import ObjectMemory

    cfg = small_cfg()
    cfg.coordination.single_memory_approacher = single
    cfg.policy.start_scan_turns = 0
    memory = ObjectMemory(ExactWords(), match_threshold=0.99)
    entry = memory.add("refrigerator", 1.5, 1.5, 0.9)  # nothing there: the lead agent will reject it
    world = BoxWorld(cfg, [(0.5, 1.2, 0.0), (-2.0, -1.0, 0.0)])  # agent 0 is nearer the entry
    team = Team([NavigationAgent(cfg, i, memory=memory.replica()) for i in range(2)], memory=memory)
    team.start_subtask("refrigerator")
    far_forward_while_lead = held_steps = steps = 0
    for _ in range(120):
        actions = team.step([world.observe(i)[0] for i in range(2)])
        if not entry.rejected:
            far_forward_while_lead += actions[1] == Action.FORWARD
            held_steps += team.agents[1].orders.hold_memory
            steps += 1
        else:
            break
        for i, a in enumerate(actions):
            world.step(i, a)
    assert entry.rejected  # agent 0 walked up, looked around and found nothing (the team memory knows)
    assert team.agents[0].state.memory_rejections == 1
    if single:
        assert far_forward_while_lead == 0 and held_steps == steps  # agent 1 looked around on the spot
        # the team memory's rejection frees it in the step the team learns of it: it explores
        assert team.agents[1].lead is None and not team.agents[1].orders.hold_memory
        assert team.agents[1].state.mode == Mode.EXPLORE
    else:
        assert far_forward_while_lead > 0  # both walked towards the same place


class ConstantGateReasoner:
    """Says every view looks like the goal's room (gate 0.9) and ranks frontiers uniformly."""

    name = "constant-gate"

    def reason(self, request):
        from goalvlm.perception import ReasonResult

        n = max(1, len(request.frontiers))
        return ReasonResult("", "kitchen", {"kitchen": 1.0}, 0.9, {f.frontier_id: 1.0 / n for f in request.frontiers},
                            self.name)


@pytest.mark.parametrize(("confidence", "expected"), [("gate", 0.9), ("detector", 0.3)])
def test_the_value_map_paints_the_reasoners_gate_or_only_the_detectors_goal_score(confidence, expected):
    cfg = GoalVLMConfig()
    cfg.policy.name = "goalvlm"
    cfg.value_map.confidence = confidence
    agent = NavigationAgent(cfg, reasoner=ConstantGateReasoner())
    agent.start_subtask("refrigerator")
    weak = Detection(prompt="refrigerator", score=0.3, box=(0, 0, 4, 4), mask=np.ones((4, 4), bool))
    assert agent.perception.step_confidence(agent.goal, weak) == pytest.approx(expected)
    assert agent.perception.step_confidence(agent.goal, None) == pytest.approx(0.9 if confidence == "gate" else 0.0)


def test_among_instances_the_named_labels_rank_alike_a_description_walks_to_the_best_detection():
    from goalvlm.backends.prior import PriorReasoner
    from goalvlm.memory import ObjectMemory
    from goalvlm.text import get_text_encoder

    cfg = small_cfg("goalvlm")
    memory = ObjectMemory(get_text_encoder())
    kitchen_book = memory.add("book", 2.0, -1.5, 0.95)  # the better detection, beside a stove and a fridge
    bedroom_book = memory.add("book", -2.0, 1.5, 0.70)
    for label, x, y in [("bookshelf", 2.5, -1.5), ("stove", 1.5, -1.0), ("refrigerator", 2.5, -1.0),
                        ("bookshelf", -2.5, 1.5), ("bed", -1.5, 1.0), ("nightstand", -2.5, 1.0)]:
        memory.add(label, x, y, 0.9)
    world = BoxWorld(cfg, [(0.0, 0.0, 0.0)])
    agent = NavigationAgent(cfg, 0, memory=memory, reasoner=PriorReasoner())
    agent.start_subtask("chair")
    agent.perceive(world.observe(0)[0])  # a pose to ask from
    agent.start_subtask("the yellow book on the bookshelf in the bedroom")
    # both books have a bookshelf beside them: the named labels do not decide
    assert [s for s, _ in memory.head_noun_ranked("the yellow book on the bookshelf in the bedroom")] == [1, 1]
    assert agent.lead is kitchen_book and bedroom_book is not kitchen_book


@pytest.mark.parametrize("max_leads", [1, 2])
def test_after_a_rejected_remembered_instance_the_next_one_is_walked_to_up_to_memory_max_leads(max_leads):
    from goalvlm.memory import ObjectMemory

    cfg = small_cfg()
    cfg.policy.start_scan_turns = 0
    cfg.policy.memory_max_leads = max_leads
    memory = ObjectMemory(ExactWords(), match_threshold=0.99)
    first = memory.add("refrigerator", -1.0, 1.2, 0.9)  # neither place holds the goal (no detector here)
    second = memory.add("refrigerator", -2.2, 1.4, 0.8)
    world = BoxWorld(cfg, [(-2.0, -1.0, 0.0)])
    agent = NavigationAgent(cfg, 0, memory=memory)
    agent.start_subtask("refrigerator")
    assert agent.lead is first
    leads = []
    for _ in range(200):
        agent.perceive(world.observe(0)[0])
        world.step(0, agent.act())
        if agent.lead is not None and (not leads or leads[-1] is not agent.lead):
            leads.append(agent.lead)
        if second.rejected or (first.rejected and agent.lead is None):
            break
    assert first.rejected
    if max_leads == 1:
        assert leads == [first] and not second.rejected and agent.state.mode == Mode.EXPLORE
    else:
        assert leads == [first, second] and second.rejected
    assert agent.state.memory_rejections == max_leads
    assert agent.state.memory_hits == 1  # one subtask that started with a remembered instance


def _square_detection(prompt: str, score: float, r0: int, c0: int, side: int, shape=(64, 64)) -> Detection:
    mask = np.zeros(shape, bool)
    mask[r0:r0 + side, c0:c0 + side] = True
    return Detection(prompt=prompt, score=score, box=(c0, r0, c0 + side, r0 + side), mask=mask)


@pytest.mark.parametrize("overlap", ["iou", "smaller"])
def test_a_small_objects_head_noun_on_a_mask_a_pixel_wider_verifies_it_only_by_the_smaller_mask(overlap):
    """Two prompts' masks of one small object differ by a pixel at the boundary: a 6 x 6 px core against a
    10 x 10 px mask has IoU 0.36 but lies wholly inside it. A neighbour's mask touching it never matches."""
    cfg = small_cfg("goalvlm")
    cfg.goal.mask_overlap = overlap
    agent = NavigationAgent(cfg, 0)
    agent.start_subtask(DESCRIPTION)
    description = _square_detection(DESCRIPTION, 0.8, 20, 20, 6)
    head = _square_detection("refrigerator", 0.8, 18, 18, 10)
    verdict = agent.goal.verify([description, head], cfg.goal)
    kept, missed = verdict.kept, verdict.head_missed
    assert (kept, missed) == (([description], []) if overlap == "smaller" else ([], [description]))
    neighbour = _square_detection("refrigerator", 0.8, 20, 26, 10)  # shares no pixel, abuts its right side
    touching = _square_detection("refrigerator", 0.8, 20, 25, 10)  # overlaps its last column: 6 of 36 px
    verdict = agent.goal.verify([description, neighbour, touching], cfg.goal)
    assert (verdict.kept, verdict.head_missed) == ([], [description])


class FavoursFrontier:
    """A reasoner that rates one frontier id far above the others."""

    name = "favours-one"

    def __init__(self, favourite: int):
        self.favourite = favourite

    def reason(self, request):
        from goalvlm.perception import ReasonResult

        raw = {f.frontier_id: (0.9 if f.frontier_id == self.favourite else 0.1) for f in request.frontiers}
        total = sum(raw.values())
        return ReasonResult(caption="", room_type="unknown", room_probabilities={}, gate=0.5,
                            frontier_scores={k: v / total for k, v in raw.items()}, backend=self.name)


def test_near_the_start_of_a_subtask_the_distance_term_weighs_start_distance_weight():
    from goalvlm.frontiers import Frontier

    cfg = small_cfg("goalvlm")
    cfg.policy.start_distance_weight = 0.95
    cfg.policy.start_distance_path_m = 3.0
    agent = NavigationAgent(cfg, 0, reasoner=FavoursFrontier(favourite=2))
    agent.start_subtask("refrigerator")
    agent.localise((0.0, 0.0, 0.0))

    def frontier(fid: int, col: int, distance: float) -> Frontier:
        return Frontier(fid, np.array([[100, col]]), 20, (100.0, float(col)), (100, col), distance, 1.0)

    near, far = frontier(1, 140, 2.0), frontier(2, 160, 3.0)

    def pick() -> int:
        situation = Situation(0, (0.0, 0.0, 0.0), "refrigerator", [], agent.subtask_path_m)
        utilities = agent.scorer.utilities([near, far], situation)
        return [near, far][int(np.argmax(utilities))].frontier_id

    assert pick() == near.frontier_id  # at the start: the near frontier, though the reasoner rates it low
    agent.subtask_path_m = 3.5
    assert pick() == far.frontier_id  # once the agent has walked a few metres: distance_weight again
    cfg.policy.start_distance_weight = None
    agent.subtask_path_m = 0.0
    assert pick() == far.frontier_id  # off: distance_weight throughout


@pytest.mark.parametrize("colour_weight", [0.0, 0.01])
def test_a_description_walks_first_to_the_remembered_instance_whose_colour_it_names(colour_weight):
    from goalvlm.memory import ObjectMemory
    from goalvlm.text import get_text_encoder

    cfg = small_cfg("goalvlm")
    cfg.policy.memory_colour_weight = colour_weight
    memory = ObjectMemory(get_text_encoder())
    red = memory.add("book", -2.5, -1.5, 0.95, colour=(180, 35, 35))  # the better detection, another colour
    detector = GoalBoxDetector(len(world_boxes()), label="book")
    world = BoxWorld(cfg, [(0.45, 0.3, math.pi / 2)])  # in the doorway's room, facing the box
    agent = NavigationAgent(cfg, 0, detector=detector, memory=memory)
    agent.start_subtask("chair")
    obs, detector.ids = world.observe(0)
    obs.rgb[detector.ids == detector.goal_id] = (215, 185, 45)  # the box is a yellow "book"
    agent.perceive(obs)
    yellow = next(e for e in memory.entries if e is not red)
    if colour_weight:
        assert yellow.colour is not None and np.allclose(yellow.colour, (215, 185, 45))
    else:
        assert yellow.colour is None  # nothing is kept that nothing uses
    agent.start_subtask("the yellow book on the shelf in the kitchen")
    assert agent.lead is (yellow if colour_weight else red)


@pytest.mark.parametrize("sofa_at, stops", [((0.45, 0.6), True), ((-2.5, -1.5), False), (None, False)])
def test_a_description_goal_is_refused_at_the_stop_where_none_of_its_named_landmarks_is_near(sofa_at, stops):
    """"next to the sofa": the refrigerator is STOPped at only where the team memory holds a sofa near it."""
    from goalvlm.memory import ObjectMemory

    description = "the large silver refrigerator next to the sofa in the kitchen"
    cfg = small_cfg()
    cfg.goal.check_relations = True
    cfg.policy.start_scan_turns = 0
    cfg.policy.landmark_vocabulary = ["refrigerator", "sofa"]
    memory = ObjectMemory(ExactWords(), match_threshold=0.99)
    if sofa_at is not None:
        memory.add("sofa", *sofa_at, 0.9)
    world = BoxWorld(cfg, [(0.45, 0.5, math.pi / 2)])  # 0.8 m in front of the goal, facing it

    class Detector(GoalBoxDetector):
        def detect(self, rgb, prompts, threshold=0.3, ground_truth=None):
            mask = self.ids == self.goal_id
            if mask.sum() < 15:
                return []
            return [Detection(prompt=p, score=0.9, box=(0, 0, 1, 1), mask=mask)
                    for p in prompts if p in (description, "refrigerator")]

    det = Detector(len(world_boxes()))
    agent = NavigationAgent(cfg, 0, detector=det, memory=memory)
    agent.start_subtask(description)
    assert agent.goal.anchors == {"sofa"}
    actions, confirmed = [], None
    for _ in range(40):
        obs, det.ids = world.observe(0)
        agent.perceive(obs)
        confirmed = agent.projector.confirmed or confirmed
        actions.append(agent.act())
        if actions[-1] == Action.STOP:
            break
        world.step(0, actions[-1])
    assert (Action.STOP in actions) == stops
    refusals = agent.state.goal_rejections.get("named landmark not near", 0)
    assert refusals == (0 if stops else 1)  # refused once: the place is not confirmed again
    if not stops:  # after a full turn on the spot looking for the sofa
        look = cfg.goal.relation_look_turns
        first_turn = next(i for i, a in enumerate(actions) if a != Action.FORWARD)
        assert all(a.is_turn for a in actions[first_turn:first_turn + look])
    # and given up: a teammate that adopted the goal does not hand it back (Team._share_goal)
    assert confirmed is not None and agent.gave_up_on(confirmed) == (not stops)
    # switched off, or for a bare category, nothing is checked
    agent.start_subtask("refrigerator")
    assert agent.goal.anchors == set()


def test_a_remembered_instance_rejected_for_a_description_stays_rejected_on_the_next_subtask():
    """A remembered instance looked at up close without confirming the goal is never offered again."""
    from goalvlm.memory import ObjectMemory

    cfg = small_cfg()
    cfg.policy.start_scan_turns = 0
    cfg.policy.memory_max_leads = 1
    memory = ObjectMemory(ExactWords(), match_threshold=0.99)
    fridge = memory.add("refrigerator", -1.0, 1.2, 0.9)  # no detector: the look there never confirms it
    world = BoxWorld(cfg, [(-2.0, -1.0, 0.0)])
    agent = NavigationAgent(cfg, 0, memory=memory)

    def walk_until_rejected(goal: str) -> None:
        agent.start_subtask(goal)
        assert agent.lead is fridge
        for _ in range(200):
            agent.perceive(world.observe(0)[0])
            world.step(0, agent.act())
            if fridge.rejected:
                return
        raise AssertionError(f"never rejected ({agent.state.why})")

    walk_until_rejected(DESCRIPTION)
    agent.start_subtask("sofa")
    assert fridge.rejected
    agent.start_subtask("refrigerator")
    assert agent.lead is None  # not offered to a later goal either


def test_a_description_without_its_head_noun_is_a_hint_only_on_a_landmark_it_names():
    """"the pink mug on the coffee table in the living room" scores the coffee table's mask (the mug is too
    small to be detected from afar) and, by its room words, a sofa's: only the coffee table is worth a walk."""
    from goalvlm.agent.goal import HEAD_MISSED, Goal
    from goalvlm.perception import Detection

    cfg = GoalVLMConfig()
    goal = Goal.parse("the pink mug on the coffee table in the living room", cfg, with_memory=True)
    assert goal.support == {"coffee table"}

    def det(prompt, score, cols):
        mask = np.zeros((40, 60), bool)
        mask[10:30, cols[0]:cols[1]] = True
        return Detection(prompt=prompt, score=score, box=(cols[0], 10, cols[1], 30), mask=mask)

    table, sofa = (5, 25), (35, 55)
    verdict = goal.verify([det(goal.text, 0.6, table), det("coffee table", 0.8, table),
                           det(goal.text, 0.5, sofa), det("sofa", 0.9, sofa)], cfg.goal)
    assert verdict.kept == [] and verdict.rejections.count(HEAD_MISSED) == 2
    assert len(verdict.head_missed) == 2
    assert [d.score for d in verdict.hints] == [0.6]  # the coffee table's
    # a description naming no landmark of the vocabulary keeps every such detection as a hint
    plain = Goal.parse("the pink mug in the living room", cfg, with_memory=True)
    assert plain.support == frozenset()
    verdict = plain.verify([det(plain.text, 0.5, sofa), det("sofa", 0.9, sofa)], cfg.goal)
    assert [d.score for d in verdict.hints] == [0.5]
