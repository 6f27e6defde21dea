"""``NavigationAgent``: one robot's GoalVLM policy, a short composition of a goal, perception and skills.

A step has four phases, so a team can coordinate between them (in process, ``goalvlm.team.Team``; over
Zenoh the fusion broker does the team's part with the same code):

1. ``perceive(obs)`` -- ``Perception``: map, detections, goal confirmation, value map, memory sightings;
2. ``claims()`` to the team, ``follow(orders)`` from it (``goalvlm.team.decide``);
3. ``propose(fused)`` when ``needs_frontier()``; the team allocates and calls ``assign``;
4. ``act(fused)`` -- the arbiter ticks the first applicable skill of one priority list: approach the
   confirmed goal; the start scan; follow a lead; explore. A skill that fails hands the step to
   exploring; a 30-degree turn with an unconfirmed sighting in view becomes a glance.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from goalvlm.actions import Action
from goalvlm.agent.approach import ApproachGoal, FollowLead, Progress
from goalvlm.agent.explore import Explore
from goalvlm.agent.goal import Goal
from goalvlm.agent.scorers import SCORERS, GoalVLMScorer, Situation
from goalvlm.agent.sensing import TALL, Perception
from goalvlm.agent.skills import Glance, StartScan, Status, StepContext, forget_bump_marks
from goalvlm.agent.state import AgentObservation, AgentState, FrontierChoice, Mode
from goalvlm.allocation import Proposal
from goalvlm.config import GoalVLMConfig
from goalvlm.frontiers import Frontier
from goalvlm.geometry import MapFrame
from goalvlm.goal_projector import ConfirmedGoal, GoalProjector
from goalvlm.mapping import OBSTACLE, SemanticMap
from goalvlm.memory import MemoryEntry, ObjectMemory
from goalvlm.perception import Detector, Reasoner
from goalvlm.planning import Controller, IncrementalDilation, Planner, body_kernel
from goalvlm.team import AgentClaims, AgentOrders
from goalvlm.value_map import ValueMap

_TRAIL_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
_BUMP_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9))


def agent_map_config(cfg: GoalVLMConfig) -> GoalVLMConfig:
    """``cfg`` with the agent's map channels: at least one semantic channel, for "tall" obstacle points (walls,
    wardrobes) that block a line of sight at camera height; low furniture does not hide what is behind it, so
    it must not veto a detection."""
    map_cfg = cfg.model_copy(deep=True)
    map_cfg.mapping.num_semantic_channels = max(1, cfg.mapping.num_semantic_channels)
    return map_cfg


class NavigationAgent:
    """One robot's mapper + GoalProjector + value map + skills + FMM planner + controller. All state is per
    instance; ``memory`` is this agent's replica of the team memory."""

    def __init__(self, cfg: GoalVLMConfig, agent_id: int = 0, detector: Detector | None = None,
                 reasoner: Reasoner | None = None, memory: ObjectMemory | None = None,
                 frame: MapFrame | None = None, seed: int = 0) -> None:
        if cfg.policy.name not in SCORERS:
            raise ValueError(f"unknown policy {cfg.policy.name!r}, expected one of {tuple(SCORERS)}")
        self.cfg, self.agent_id, self.memory = cfg, agent_id, memory
        self.frame = frame if frame is not None else MapFrame.from_config(cfg.mapping)
        self.map = SemanticMap(agent_map_config(cfg), self.frame)
        self.value_map = ValueMap(cfg, self.frame)
        self.projector = GoalProjector(cfg, self.frame)
        self.planner = Planner(cfg, self.frame.shape)
        self.controller = Controller(cfg, self.frame.shape)
        self.state = AgentState(agent_id=agent_id)
        rng = np.random.default_rng(seed + 7919 * agent_id)
        self.perception = Perception(cfg, self.frame, self.map, self.value_map, self.projector, detector, reasoner,
                                     memory, self.state)
        if cfg.policy.name == "goalvlm":
            scorer = GoalVLMScorer(cfg, rng, self.frame, self.value_map, reasoner, memory, self.state)
        else:
            scorer = SCORERS[cfg.policy.name](cfg, rng)
        self.scorer = scorer
        p = cfg.policy
        progress = Progress()
        self.approach = ApproachGoal(self.projector, memory, progress, cfg.goal.relation_radius_m)
        self.scan = StartScan(p.start_scan_turns)
        self.leads = FollowLead(memory, self.projector, progress, p.use_memory, p.memory_max_leads,
                                p.memory_colour_weight)
        self.explore = Explore(cfg, self.frame, scorer, self.controller, self.planner, self.state,
                               lambda: self.map.grid)
        self.glance = Glance(p.glance_turns)
        self.goal: Goal | None = None
        self.subtask_path_m = 0.0  # how far this agent walked in the current subtask
        # cells the agent's centre has occupied: the planner forces these free (the footprint disc of the
        # map's VISITED channel is wider than that and would erase collision marks right in front of the agent)
        self.trail = np.zeros(self.frame.shape, bool)
        self._pose: tuple[float, float, float] | None = None
        self._orders = AgentOrders()
        self._team_trail: np.ndarray | None = None
        self._team_close_seen: np.ndarray | None = None
        self._team_bodies: np.ndarray | None = None
        self._body_kernel = body_kernel(cfg)
        # the trail and the bump marks change by a few cells a step: their dilations are kept and updated there
        self._grown_trail = IncrementalDilation(_TRAIL_KERNEL)
        self._near_bump = IncrementalDilation(_BUMP_KERNEL)
        self._trail_bodies = IncrementalDilation(self._body_kernel)

    # ------------------------------------------------------------------ what it claims (read-only)
    @property
    def pose(self) -> tuple[float, float, float] | None:
        return self._pose

    @property
    def confirmed_goal(self) -> ConfirmedGoal | None:
        return self.projector.confirmed

    @property
    def lead(self) -> MemoryEntry | None:
        return self.leads.lead

    @property
    def orders(self) -> AgentOrders:
        return self._orders

    @property
    def target(self) -> Frontier | None:
        """The frontier the agent is heading to (after ``needs_frontier``: the one the team must hold out)."""
        return self.explore.target

    @property
    def close_seen(self) -> np.ndarray:
        return self.perception.close_seen

    @property
    def exhausted(self) -> bool:
        return self.explore.exhausted

    @property
    def choice_log(self) -> list[FrontierChoice] | None:
        return getattr(self.scorer, "choice_log", None)

    @choice_log.setter
    def choice_log(self, log: list[FrontierChoice] | None) -> None:
        if isinstance(self.scorer, GoalVLMScorer):
            self.scorer.choice_log = log

    def localise(self, pose: tuple[float, float, float]) -> None:
        """Take a pose without perceiving (a map handed over from elsewhere, a relocalisation)."""
        self._pose = pose

    def gave_up_on(self, goal: ConfirmedGoal) -> bool:
        """Whether this agent dropped ``goal`` (or one in the same place) in this subtask."""
        return self.approach.gave_up_on(goal, self.cfg.goal.same_place_radius_m)

    # ------------------------------------------------------------------ task
    def start_subtask(self, goal_text: str) -> None:
        """A new target. Maps, value map evidence of *space* and the memory persist; goal state resets."""
        self.goal = Goal.parse(goal_text, self.cfg, with_memory=self.memory is not None)
        s = self.state
        s.goal_text, s.mode, s.why = self.goal.text, Mode.EXPLORE, "new subtask"
        s.goal_world, s.goal_source, s.goal_detections, s.goal_rejections = None, None, 0, {}
        self.approach.reset(self.goal.anchors)
        self.projector.reset()
        self.value_map.reset()  # the value map is goal-specific: c_t scored this goal's plausibility
        self.controller.reset(clear_collisions=False)
        self.planner.reset()
        self.explore.reset()
        self.leads.reset(self.goal.text)
        self.scan.reset()
        self.glance.reset()
        # a new target is looked for up close again (what was seen from afar may hold it)
        self.close_seen[:] = False
        self.subtask_path_m = 0.0
        if self.leads.choose_lead():
            s.memory_hits += 1

    # ------------------------------------------------------------------ phase 1
    def perceive(self, obs: AgentObservation) -> None:
        if self._pose is not None:
            self.subtask_path_m += math.hypot(obs.pose[0] - self._pose[0], obs.pose[1] - self._pose[1])
        self._pose = obs.pose
        self.state.steps += 1
        self.explore.on_step()
        self.trail[self._cell()] = True
        radius = self.cfg.goal.same_place_radius_m
        percept = self.perception.sense(obs, self.goal, self.sight_blockers,
                                        lambda xy: self.approach.refused_here(xy, radius))
        self.glance.sighting = percept.sighting
        p = self.cfg.policy
        if percept.confirmed is not None:
            self.state.goal_world = percept.confirmed.centroid_world
            self.state.goal_source = "detector"
        elif percept.hints and self.leads.lead is None and self.leads.inspect is None and p.inspect_radius_m > 0:
            best = max(percept.hints, key=lambda d: d.score)
            seen = self.projector.project(best.mask, obs.depth, obs.pose, obs.intrinsics, self.map.grid[TALL] > 0.5,
                                          camera_height_m=obs.camera_height_m,
                                          elevation_rad=obs.elevation_rad, roll_rad=obs.roll_rad)
            if seen is not None and seen.accepted and self.leads.consider(
                    seen.centroid_world, obs.pose, p.inspect_radius_m, p.inspect_skip_radius_m):
                self.state.inspections += 1

    # ------------------------------------------------------------------ phase 2: the team
    def claims(self) -> AgentClaims:
        lead = self.leads.lead.entry_id if self.leads.lead is not None else None
        return AgentClaims(agent_id=self.agent_id, pose=self._pose, goal=self.projector.confirmed, lead=lead,
                           gave_up=tuple(self.approach.abandoned), exhausted=self.explore.exhausted)

    def see_team(self, trail: np.ndarray | None, close_seen: np.ndarray | None, bodies: np.ndarray | None) -> None:
        """The team's view of this step: where every agent has stood (``trail``, grown by a body in
        ``bodies`` where teammates map each other), and what any agent looked at from up close."""
        self._team_trail, self._team_close_seen, self._team_bodies = trail, close_seen, bodies

    def follow(self, orders: AgentOrders) -> None:
        """Adopt a teammate's goal, hold back from a goal or lead a teammate is nearer, and know whether every
        teammate is out of frontiers too."""
        if orders.adopt is not None and self.projector.confirmed is None:
            self.projector.adopt(orders.adopt)
        self._orders = orders

    # ------------------------------------------------------------------ phase 3: frontiers
    def needs_frontier(self) -> bool:
        if self.approach.applicable():
            return False
        self.leads.refresh(self.state)
        if self.leads.applicable() or self.scan.applicable() or self.state.mode != Mode.EXPLORE:
            return False
        return self.explore.needs_frontier(self._rc())

    def propose(self, fused: np.ndarray) -> Proposal:
        situation = Situation(self.agent_id, self._pose, self.state.goal_text, self.perception.visible_labels,
                              self.subtask_path_m)
        close = self._team_close_seen if self._team_close_seen is not None else self.close_seen
        return self.explore.propose(fused, self._cell(), self._visited, close,
                                    lambda: forget_bump_marks(self.controller, self.state), situation)

    def assign(self, frontier: Frontier | None, utility: float = 0.0) -> None:
        self.explore.assign(frontier, utility)

    # ------------------------------------------------------------------ phase 4: the arbiter
    def act(self, fused: np.ndarray | None = None) -> Action:
        if self._pose is None:
            raise RuntimeError("perceive() must be called before act()")
        if self.state.mode == Mode.STOP:
            return Action.STOP
        ctx = self._context(fused if fused is not None else self.map.grid)
        self.controller.update(ctx.rc, self._pose[2])
        skill = None
        if self.approach.applicable():
            # a confirmed goal ends the look-around at once; a remembered instance waits for it: turning is
            # free in path length and often confirms a nearer instance of the goal
            self.scan.cancel()
            skill = self.approach
        else:
            self.leads.refresh(self.state)
        if skill is None:
            skill = self.leads if self.leads.applicable() and not self.scan.applicable() else (
                self.scan if self.scan.applicable() else self.explore)
        tick = skill.tick(ctx)
        if tick.status == Status.FAILED:
            failure = tick.reason
            skill, tick = self.explore, self.explore.tick(ctx)
            self.state.why = f"{failure}; {tick.reason}"
        if self.glance.applicable(tick.action, self.projector.confirmed is not None):
            skill, tick = self.glance, self.glance.tick(ctx)
        self.state.skill = skill.name
        self.state.last_action = tick.action
        if tick.action == Action.STOP:
            self.state.mode = Mode.STOP
        return tick.action

    # ------------------------------------------------------------------ the step's context
    def _context(self, grid: np.ndarray) -> StepContext:
        return StepContext(cfg=self.cfg, frame=self.frame, pose=self._pose, rc=self._rc(), cell=self._cell(),
                           grid=grid, obstacle=grid[OBSTACLE] > 0.5, visited=self._visited(), state=self.state,
                           controller=self.controller, planner=self.planner, orders=self._orders,
                           subtask_path_m=self.subtask_path_m)

    def _rc(self) -> tuple[float, float]:
        return self.frame.world_to_rc(self._pose[0], self._pose[1])

    def _cell(self) -> tuple[int, int]:
        r, c = self._rc()
        n = self.frame.size_cells
        return (min(max(int(math.floor(r)), 0), n - 1), min(max(int(math.floor(c)), 0), n - 1))

    def _visited(self) -> np.ndarray:
        """Where agents' centres have been, grown by 2 cells so an agent is never boxed in by the inflation
        of its own collision marks (those start ~4 cells ahead, so they still block the way forward)."""
        trail = self.trail if self._team_trail is None else self._team_trail
        grown = self._grown_trail(trail)
        # a bump is newer evidence than having stood nearby: never force cells next to a collision mark free
        near_bump = self._near_bump(self.controller.collision)
        return (grown & ~near_bump) | trail

    def sight_blockers(self, tall: np.ndarray) -> np.ndarray:
        """The tall cells that may hide the goal from the agent: none within an agent radius of where an agent
        has stood, where nothing static can be -- a teammate's body mapped there would veto every later sighting
        through that spot, often of the goal the teammate stood next to."""
        if not self.cfg.goal.wall_check_skips_trails:
            return tall
        bodies = self._team_bodies
        if bodies is None:
            bodies = self._trail_bodies(self.trail if self._team_trail is None else self._team_trail)
        return tall & ~bodies
