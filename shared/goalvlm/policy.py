"""The GoalVLM agent policy (the paper's Algorithm 1) as a step function, plus the baselines.

One ``NavigationAgent`` per robot. A step has four phases, so a team can coordinate between them (in
process, ``goalvlm.team.Team``; over Zenoh, the fusion broker does the team's part with the same code):

1. ``perceive(obs)`` -- map update, detection of the goal and the landmark vocabulary, GoalProjector
   (``N_confirm`` consecutive consistent detections), value-map update with the step's confidence ``c_t``,
   and the sightings for the team's object memory.
2. ``claims()`` to the team, ``follow(orders)`` from it (``goalvlm.team.decide``): a teammate's goal to
   adopt, whether to hold back from a goal or a remembered instance a teammate is nearer.
3. ``propose(fused)`` -- only when ``needs_frontier()``: frontier candidates (up to K) on the fused map and
   their utilities ``U = (1-w) s_vlm + w v_ucb``; the team allocates them and calls ``assign``.
4. ``act(fused)`` -- approach a confirmed (or remembered) goal and STOP within the stop radius, or plan
   with FMM to the assigned frontier; the discrete controller gives the action.

Every decision is inspectable in ``agent.state`` (mode, goal, frontier, why, degraded backends).

Policies (``PolicyConfig.name``): ``goalvlm`` (reasoner + value map), ``nearest-frontier`` (Yamauchi:
utility is minus the path distance), ``random`` (a random reachable frontier). All of them detect and
approach the goal the same way, so comparisons isolate the exploration strategy.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from enum import StrEnum

import cv2
import numpy as np

from goalvlm.actions import Action
from goalvlm.allocation import Proposal, same_frontier
from goalvlm.appearance import mask_colour
from goalvlm.config import GoalVLMConfig
from goalvlm.frontiers import Frontier, extract_frontiers, keep_candidates
from goalvlm.geometry import CameraIntrinsics, MapFrame, camera_mount, wrap_angle
from goalvlm.goal_projector import REJECT_ABANDONED, ConfirmedGoal, GoalObservation, GoalProjector
from goalvlm.language import broader_name, head_noun, is_description, named_landmarks
from goalvlm.mapping import EXPLORED, NUM_BASE_CHANNELS, OBSTACLE, SemanticMap
from goalvlm.memory import MemoryEntry, ObjectMemory
from goalvlm.perception import (
    BackendUnavailable,
    Detection,
    Detector,
    FrontierQuery,
    GroundTruth,
    Reasoner,
    ReasonRequest,
    ReasonResult,
)
from goalvlm.planning import Controller, Planner, dilate_mask, traversable_map
from goalvlm.team import AgentClaims, AgentOrders, goal_distance_cells
from goalvlm.value_map import ValueMap, ViewRays

POLICIES = ("goalvlm", "nearest-frontier", "random")
_TRAIL_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
_BUMP_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9))
TALL = NUM_BASE_CHANNELS  # the map channel of obstacles tall enough to block a line of sight


class Mode(StrEnum):
    EXPLORE = "explore"
    APPROACH = "approach"
    STOP = "stop"


@dataclass
class AgentObservation:
    rgb: np.ndarray | None
    depth: np.ndarray
    pose: tuple[float, float, float]
    intrinsics: CameraIntrinsics
    step: int = 0
    ground_truth: GroundTruth | None = None  # only the sim detector reads it
    camera_height_m: float | None = None


@dataclass
class AgentState:
    """What the agent is doing and why (published on the bus, drawn in reports)."""

    agent_id: int
    mode: Mode = Mode.EXPLORE
    goal_text: str = ""
    goal_world: tuple[float, float] | None = None
    goal_source: str | None = None  # "detector" | "memory" | "inspect"
    frontier_id: int | None = None
    frontier_world: tuple[float, float] | None = None
    why: str = "no task"
    degraded: dict[str, str] = field(default_factory=dict)
    replans: int = 0
    steps: int = 0
    last_action: Action | None = None
    detections: int = 0
    memory_hits: int = 0
    goal_detections: int = 0  # frames with a detection of the goal above the threshold (this subtask)
    collision_resets: int = 0  # times the agent forgot its bump marks because nothing was reachable with them
    goal_rejections: dict[str, int] = field(default_factory=dict)  # projections the GoalProjector refused
    memory_rejections: int = 0
    inspections: int = 0  # places a description pointed at that the agent walked up to for a closer look


@dataclass
class FrontierChoice:
    """One goalvlm frontier choice, for diagnostics (``NavigationAgent.choice_log``): every frontier on offer
    (blacklist dropped, priority order) with what each term of the utility says about it."""

    goal: str
    world_xy: list[tuple[float, float]]
    distance_m: list[float]
    reasoner: list[float] | None  # the reasoner's scores over every frontier (None without reasoning)
    value_map: list[float]  # the value map's normalised score over every frontier
    candidates: list[int]  # which of them the utility chose among (the K)
    chosen: int  # the utility's best candidate (before allocation and hysteresis)
    goal_m: list[float] | None = None  # geodesic distance from each to the goal, where the caller knows it
    position: int | None = None  # the subtask's place in its episode's chain, where the caller knows it


class NavigationAgent:
    """One robot's mapper + GoalProjector + value map + frontier scoring + FMM planner + controller.

    All state is per instance (no class attributes are mutated), so agents never leak into each other.
    ``memory`` may be shared by a team (it is the team's object memory).
    """

    def __init__(
        self,
        cfg: GoalVLMConfig,
        agent_id: int = 0,
        detector: Detector | None = None,
        reasoner: Reasoner | None = None,
        memory: ObjectMemory | None = None,
        frame: MapFrame | None = None,
        seed: int = 0,
    ) -> None:
        if cfg.policy.name not in POLICIES:
            raise ValueError(f"unknown policy {cfg.policy.name!r}, expected one of {POLICIES}")
        self.cfg = cfg
        self.agent_id = agent_id
        self.detector = detector
        self.reasoner = reasoner
        self.memory = memory
        self.frame = frame if frame is not None else MapFrame.from_config(cfg.mapping)
        # one semantic channel: "tall" obstacle points (walls, wardrobes) that block a line of sight at camera
        # height; low furniture does not hide what is behind it, so it must not veto a detection
        map_cfg = cfg.model_copy(deep=True)
        map_cfg.mapping.num_semantic_channels = max(1, cfg.mapping.num_semantic_channels)
        self.map = SemanticMap(map_cfg, self.frame)
        self.value_map = ValueMap(cfg, self.frame)
        self.projector = GoalProjector(cfg, self.frame)
        self.planner = Planner(cfg, self.frame.shape)
        self.controller = Controller(cfg, self.frame.shape)
        self.rng = np.random.default_rng(seed + 7919 * agent_id)
        self.state = AgentState(agent_id=agent_id)
        self.res = self.frame.resolution_m
        self._pose: tuple[float, float, float] | None = None
        self.subtask_path_m = 0.0  # how far this agent walked in the current subtask
        self._target: Frontier | None = None
        self._target_utility = 0.0
        self._steps_since_replan = 0
        self._no_frontier_steps = 0
        self._memory_goal: MemoryEntry | None = None
        self._leads_taken = 0  # remembered instances walked to in this subtask (policy.memory_max_leads)
        self._leads_dropped: set[int] = set()  # entry ids rejected or found unreachable in this subtask
        self._goal_head: str | None = None  # a description goal's head noun, prompted to verify it
        self._goal_broader: str | None = None  # a compound object name's broader name, prompted to verify it
        self._check_only_prompts: set[str] = set()  # prompted only to check the goal: not remembered
        self._goal_anchors: set[str] = set()  # the landmarks a description's relations name, checked at the STOP
        self._anchor_look_steps = 0  # turns taken at the confirmed goal looking for them
        self._scan_left = 0  # turns left of the look-around at the start of the subtask
        # where a description goal was detected without its head noun: usually the thing it is "on" or "next
        # to" (the coffee table of "the pink mug on the coffee table"); the agent walks up to look closely
        self._inspect: tuple[float, float] | None = None
        self._inspected: list[tuple[float, float]] = []
        # the team's orders of this step (``follow``): a teammate is nearer the shared confirmed goal, or the
        # same remembered instance, so this agent looks around instead of walking (the team's path length
        # counts every step any agent moves); and whether every teammate is out of frontiers too
        self._orders = AgentOrders()
        self._lead_look_steps = 0
        # where this step's unconfirmed detection of the goal lies, and how many steps were spent looking
        # back at sightings in a row (a 30-degree turn moves most things out of a 42-degree view)
        self._sighting: tuple[float, float] | None = None
        self._glances = 0
        self._visible_labels: list[str] = []
        self._last_scores: dict[int, float] = {}
        # set to a list to record every goalvlm frontier choice (FrontierChoice); costs extra reasoner calls
        self.choice_log: list[FrontierChoice] | None = None
        self._fused: np.ndarray | None = None
        # cells looked at from up close (small objects are only detected there); fused by the team like the map
        self.close_seen = np.zeros(self.frame.shape, bool)
        self._team_close_seen: np.ndarray | None = None
        self._approach_best = math.inf  # best path distance to the goal in this approach
        self._approach_stall = 0  # steps without getting closer
        self.exhausted = False  # no frontier, no goal: this agent has nothing left to do
        # cells the agent's centre has occupied: the planner forces these free (the footprint disc of the
        # map's VISITED channel is wider than that and would erase collision marks right in front of the agent)
        self.trail = np.zeros(self.frame.shape, bool)
        self._team_trail: np.ndarray | None = None
        self._team_bodies: np.ndarray | None = None  # the team trail grown by a body, when the team has it
        self._body_kernel = body_kernel(cfg)
        self._last_proposal: Proposal | None = None
        self._arrival_steps = 0
        self._second_pass = False
        self._blacklist: list[tuple[int, int]] = []  # waypoints reached or given up on: not offered again
        # confirmed goals this agent could not get closer to in this subtask: not adopted from a teammate again
        # (the teammate that holds it walks there instead of waiting on an agent that is stuck)
        self._abandoned_goals: list[tuple[float, float]] = []
        self._refused_goals: list[tuple[float, float]] = []  # abandoned near the goal: see refuse_abandoned_within_m

    # ------------------------------------------------------------------ task
    def start_subtask(self, goal_text: str) -> None:
        """A new target. Maps, value map evidence of *space* and the memory persist; goal state resets."""
        if not goal_text or not goal_text.strip():
            raise ValueError("goal text must be a non-empty string")
        self.state.goal_text = goal_text.strip()
        self.state.mode = Mode.EXPLORE
        self.state.goal_world = None
        self.state.goal_source = None
        self.state.why = "new subtask"
        self.state.goal_detections = 0
        self.state.goal_rejections = {}
        verify = self.cfg.goal.verify_descriptions and is_description(goal_text)
        self._goal_head = head_noun(goal_text) if verify else None
        self._goal_broader = broader_name(self._goal_head or goal_text) if self.cfg.goal.reject_broader_name else None
        self._check_only_prompts = {self._goal_broader} - {None, *self.cfg.policy.landmark_vocabulary}
        self._goal_anchors = set()
        self._anchor_look_steps = 0
        if verify and self.cfg.goal.check_relations and self.memory is not None:
            self._goal_anchors = set(named_landmarks(goal_text, self.cfg.policy.landmark_vocabulary))
            self._goal_anchors -= {self._goal_head, self._goal_broader}
        self.projector.reset()
        self.value_map.reset()  # the value map is goal-specific: c_t scored this goal's plausibility
        self.controller.reset(clear_collisions=False)
        self.planner.reset()
        self._target = None
        self._steps_since_replan = 0
        self._no_frontier_steps = 0
        self._memory_goal = None
        self._lead_look_steps = 0
        self._leads_taken = 0
        self._leads_dropped.clear()
        self._inspect = None
        self._inspected = []
        self._blacklist = []
        self._abandoned_goals = []
        self._refused_goals = []
        self._second_pass = False
        self._scan_left = self.cfg.policy.start_scan_turns
        # a new target is looked for up close again (what was seen from afar may hold it)
        self.close_seen[:] = False
        self._approach_best = math.inf
        self._approach_stall = 0
        self.exhausted = False
        self.subtask_path_m = 0.0
        if self._choose_memory_lead():
            self.state.memory_hits += 1

    def _choose_memory_lead(self) -> bool:
        """Set ``_memory_goal`` to the best remembered instance of the goal not dropped in this subtask: the
        best match (similarity x score); for a description goal with no match, the best instance of its head
        noun by the labels it names near each (``ObjectMemory.head_noun_ranked``) -- the detector scores the
        head noun alone, so among several instances the surroundings tell which one the description means."""
        if self.memory is None or not self.cfg.policy.use_memory:
            return False
        dropped = self._leads_dropped
        ranked = [e for _, e in self.memory.ranked(self.state.goal_text) if e.entry_id not in dropped]
        if not ranked:
            ranked = [e for _, e in self.memory.head_noun_ranked(self.state.goal_text,
                                                                 self.cfg.policy.memory_colour_weight)
                      if e.entry_id not in dropped]
        if not ranked:
            return False
        self._memory_goal = ranked[0]
        self._leads_taken += 1
        return True

    def _reason_about(self, places: list[tuple[int, float, float, float]]) -> ReasonResult | None:
        """Ask the reasoner to rank places ``(id, x, y, distance_m)`` for the goal, each described by the
        landmarks remembered near it; ``None`` (and the reasoner marked degraded) when it is unavailable."""
        x, y, th = self._pose
        radius = self.cfg.policy.landmark_radius_m
        queries = [FrontierQuery(pid, dist, float(wrap_angle(math.atan2(py - y, px - x) - th)),
                                 [] if self.memory is None else self.memory.labels_near(px, py, radius))
                   for pid, px, py, dist in places]
        try:
            return self.reasoner.reason(ReasonRequest(goal=self.state.goal_text, frontiers=queries,
                                                      visible_labels=self._visible_labels))
        except BackendUnavailable as exc:
            self.state.degraded["reasoner"] = str(exc) or "unavailable"
            return None

    # ------------------------------------------------------------------ phase 1
    def perceive(self, obs: AgentObservation) -> None:
        if self._pose is not None:
            self.subtask_path_m += math.hypot(obs.pose[0] - self._pose[0], obs.pose[1] - self._pose[1])
        self._pose = obs.pose
        self.state.steps += 1
        self._steps_since_replan += 1
        self.map.update(obs.depth, obs.pose, obs.intrinsics, self._tall_labels(obs),
                        camera_height_m=obs.camera_height_m)
        self.map.mark_visited(obs.pose)
        r, c = self._agent_cell()
        self.trail[r, c] = True
        # the frame's view rays serve both cones of this step: seen free space, and the value-map update
        rays = self.value_map.view_rays(obs.depth, obs.pose, obs.intrinsics, camera_height_m=obs.camera_height_m)
        self._mark_seen_free_space(obs, rays)
        detections, complete = self._detect(obs)
        goal_dets, head_missed = self._verified([d for d in detections if d.prompt == self.state.goal_text],
                                                detections)
        best = max(goal_dets, key=lambda d: d.score, default=None)
        obstacle = self.map.grid[TALL] > 0.5
        goal_obs = None
        if best is not None:
            goal_obs = self.projector.project(best.mask, obs.depth, obs.pose, obs.intrinsics,
                                              self._goal_sight_blockers(obstacle),
                                              camera_height_m=obs.camera_height_m,
                                              walls_crossed_only=self.cfg.goal.wall_check_crossed_only)
        if goal_obs is not None and goal_obs.accepted and self._refused_here(goal_obs.centroid_world):
            goal_obs = dataclasses.replace(goal_obs, rejected_reason=REJECT_ABANDONED)
        if best is not None:
            self.state.goal_detections += 1
            if goal_obs is None or not goal_obs.accepted:
                reason = "empty" if goal_obs is None else goal_obs.rejected_reason
                self.state.goal_rejections[reason] = self.state.goal_rejections.get(reason, 0) + 1
        if best is None and head_missed:
            # the description was seen but its head noun missed in this frame: neither a confirmation nor
            # evidence against one, so the streak of consistent detections is kept
            confirmed = self.projector.confirmed
        else:
            confirmed = self.projector.observe(best.score if best is not None else 0.0, goal_obs)
        self._sighting = None
        if confirmed is None and goal_obs is not None and goal_obs.accepted and self.projector.streak_length:
            self._sighting = goal_obs.centroid_world
        if confirmed is not None:
            self.state.goal_world = confirmed.centroid_world
            self.state.goal_source = "detector"
        elif head_missed and self._memory_goal is None and self._inspect is None:
            self._choose_inspection(head_missed, obs, obstacle)
        unverified = {id(d) for d in detections if d.prompt == self.state.goal_text} - {id(d) for d in goal_dets}
        # the broader name is asked to check the goal only: it names nothing in memory the vocabulary would not
        named = _best_label_per_mask([d for d in detections if id(d) not in unverified
                                      and d.prompt not in self._check_only_prompts],
                                     self.cfg.goal.description_mask_iou, self.cfg.goal.mask_overlap)
        self._remember(named, obs, obstacle, projected={id(best): goal_obs} if best is not None else {})
        if complete:  # else the last labels stand: the view has moved by one step
            self._visible_labels = sorted({d.prompt for d in detections
                                           if d.prompt not in (self.state.goal_text, self._goal_head)
                                           and d.prompt not in self._check_only_prompts})
        confidence = self._step_confidence(best)
        self.value_map.fuse(confidence, rays, obstacle)

    def _goal_sight_blockers(self, tall: np.ndarray) -> np.ndarray:
        """The tall cells that may hide the goal from the agent: none within an agent radius of where an agent
        has stood, where nothing static can be -- a teammate's body mapped there would veto every later sighting
        through that spot, often of the goal the teammate stood next to."""
        if not self.cfg.goal.wall_check_skips_trails:
            return tall
        bodies = self._team_bodies
        if bodies is None:
            trail = self.trail if self._team_trail is None else self._team_trail
            bodies = dilate_mask(trail, self._body_kernel)
        return tall & ~bodies

    def _tall_labels(self, obs: AgentObservation) -> np.ndarray:
        """Per-pixel semantic label 0 for points at least ``tall_obstacle_min_m`` above the floor, else -1."""
        intr = obs.intrinsics
        h, e = camera_mount(self.cfg.camera, obs.camera_height_m)
        v = (np.arange(intr.height, dtype=np.float32)[:, None] - np.float32(intr.cy)) / np.float32(intr.fz)
        depth = np.nan_to_num(obs.depth, nan=0.0, posinf=0.0)
        height = h + depth * (np.float32(math.sin(e)) - v * np.float32(math.cos(e)))
        return np.where(height >= self.cfg.policy.tall_obstacle_min_m, 0, -1).astype(np.int64)

    def _mark_seen_free_space(self, obs: AgentObservation, rays: ViewRays) -> None:
        """Cells between the camera and the first return of every column were looked through: explored.

        With the camera at 1.31 m and a 68 deg vertical field of view the floor is first seen ~1.9 m ahead,
        so points alone leave a blind ring around the agent that would stay a frontier forever.
        """
        (r0, r1, c0, c1), weights = self.value_map.cone(rays, self.map.obstacle_mask())
        if r0 == r1:
            return
        seen = weights > 0
        explored = self.map.grid[EXPLORED, r0:r1, c0:c1]
        explored[seen] = 1.0
        x, y, _ = obs.pose
        rows, cols = np.nonzero(seen)
        cx, cy = self.frame.cell_to_world(rows + r0, cols + c0)
        near = np.hypot(cx - x, cy - y) <= self.cfg.policy.close_range_m
        self.close_seen[rows[near] + r0, cols[near] + c0] = True

    def _verified(self, goal_dets: list[Detection],
                  detections: list[Detection]) -> tuple[list[Detection], list[Detection]]:
        """The goal detections of a description goal that name this very instance: its head noun is
        detected on the same mask and the description scores nearly as high (``GoalConfig``). Visibility
        (size, distance) scales both scores alike, so their ratio measures how well the attributes fit.
        Any goal detection is also refused where another object's name (``_competes``) or the goal's broader
        name ("door" for "glass door", ``GoalConfig.reject_broader_name``) scores the same mask clearly higher.
        Also returns the goal detections refused only because the head noun was not detected on them."""
        if not goal_dets:
            return goal_dets, []
        g = self.cfg.goal
        head = self._goal_head
        heads = [d for d in detections if head is not None and d.prompt == head]
        noun = head or self.state.goal_text
        rivals = [d for d in detections if g.reject_competitors and _competes(d.prompt, noun)]
        broader = [d for d in detections if self._goal_broader is not None and d.prompt == self._goal_broader]
        kept, head_missed = [], []
        for det in goal_dets:
            reference = det.score
            reason = None
            if head is not None:
                match, overlap = _best_overlap(det, heads, g.mask_overlap)
                if match is None or overlap < g.description_mask_iou:
                    reason = "head noun not detected"
                elif det.score < g.description_score_ratio * match.score:
                    reason = "attributes do not fit"
                else:
                    reference = match.score
            if reason is None and (rival := self._clearly_better(det, rivals, reference)) is not None:
                reason = f"looks more like {rival.prompt}"
            if reason is None and (plain := self._clearly_better(det, broader, reference)) is not None:
                reason = f"a plain {plain.prompt}"
            if reason is None:
                kept.append(det)
            else:
                if reason == "head noun not detected":
                    head_missed.append(det)
                self.state.goal_rejections[reason] = self.state.goal_rejections.get(reason, 0) + 1
        return kept, head_missed

    def _clearly_better(self, det: Detection, others: list[Detection], reference: float) -> Detection | None:
        """The best-scoring of ``others`` on ``det``'s mask, if its score x ``competitor_ratio`` still beats
        ``reference`` (the goal's score on it); else None."""
        g = self.cfg.goal
        best = max((o for o in others if _overlap(det, o, g.mask_overlap) >= g.description_mask_iou),
                   key=lambda o: o.score, default=None)
        return best if best is not None and best.score * g.competitor_ratio > reference else None

    def _choose_inspection(self, hints: list[Detection], obs: AgentObservation, obstacle: np.ndarray) -> None:
        """Walk up to the best description hint not looked at closely yet (``PolicyConfig.inspect_*``)."""
        p = self.cfg.policy
        if p.inspect_radius_m <= 0:
            return
        best = max(hints, key=lambda d: d.score)
        seen = self.projector.project(best.mask, obs.depth, obs.pose, obs.intrinsics, obstacle,
                                      camera_height_m=obs.camera_height_m)
        if seen is None or not seen.accepted:
            return
        cx, cy = seen.centroid_world
        if any(math.hypot(cx - ix, cy - iy) <= p.inspect_skip_radius_m for ix, iy in self._inspected):
            return
        self._inspected.append((cx, cy))
        x, y, _ = obs.pose
        if math.hypot(cx - x, cy - y) > p.inspect_radius_m:
            self._inspect = (cx, cy)
            self._lead_look_steps = 0
            self._approach_best, self._approach_stall = math.inf, 0
            self.state.inspections += 1

    def _detect(self, obs: AgentObservation) -> tuple[list[Detection], bool]:
        """This frame's detections, and whether they answer every prompt of the step (False: the landmark
        vocabulary was left out, see ``landmark_every_steps``)."""
        if self.detector is None or (obs.rgb is None and obs.ground_truth is None):
            return [], True
        goal_prompts = [self.state.goal_text]
        goal_prompts += [p for p in (self._goal_head, self._goal_broader) if p is not None]
        landmarks = []
        if self.memory is not None or self.cfg.goal.reject_competitors:
            landmarks = [p for p in self.cfg.policy.landmark_vocabulary if p not in goal_prompts]
        every = self.cfg.policy.landmark_every_steps
        with_landmarks = bool(landmarks) and (self.state.steps - 1) % every == 0
        threshold = self.cfg.goal.detection_threshold
        try:
            dets = self.detector.detect(obs.rgb, goal_prompts + (landmarks if with_landmarks else []), threshold,
                                        obs.ground_truth)
            if landmarks and not with_landmarks and any(d.prompt == self.state.goal_text for d in dets):
                # a goal detection is checked against its competitors: ask the landmarks of this frame too
                dets += self.detector.detect(obs.rgb, landmarks, threshold, obs.ground_truth)
                with_landmarks = True
        except BackendUnavailable as exc:
            self.state.degraded["detector"] = str(exc) or "unavailable"
            return [], True
        self.state.degraded.pop("detector", None)
        self.state.detections += len(dets)
        return dets, with_landmarks or not landmarks

    def _remember(self, detections: list[Detection], obs: AgentObservation, obstacle: np.ndarray,
                  projected: dict[int, GoalObservation | None]) -> None:
        """Store confident detections in the team memory; ``projected`` holds projections already made
        this step (the goal's), keyed by ``id(detection)``, so no mask is projected twice."""
        if self.memory is None:
            return
        with_colour = self.cfg.policy.memory_colour_weight > 0 and obs.rgb is not None
        for det in detections:
            if det.score < self.cfg.goal.detection_threshold:
                continue
            goal_obs = projected.get(id(det))
            if goal_obs is None:
                goal_obs = self.projector.project(det.mask, obs.depth, obs.pose, obs.intrinsics, obstacle,
                                                  camera_height_m=obs.camera_height_m)
            if goal_obs is None or not goal_obs.accepted:
                continue
            x, y = goal_obs.centroid_world
            colour = mask_colour(obs.rgb, det.mask) if with_colour else None
            self.memory.add(det.prompt, x, y, min(1.0, float(det.score)), step=obs.step, colour=colour)

    def _step_confidence(self, best_goal: Detection | None) -> float:
        """``c_t``: the reasoner's gate (is the target plausibly here) or, without reasoning, the detector."""
        det = 0.0 if best_goal is None else float(best_goal.score)
        if (self.cfg.policy.name != "goalvlm" or not self.cfg.policy.use_reasoning or self.reasoner is None
                or self.cfg.value_map.confidence == "detector"):
            return float(np.clip(det, 0.0, 1.0))
        try:
            result = self.reasoner.reason(ReasonRequest(goal=self.state.goal_text, frontiers=[],
                                                        visible_labels=self._visible_labels))
        except BackendUnavailable as exc:
            self.state.degraded["reasoner"] = str(exc) or "unavailable"
            return float(np.clip(det, 0.0, 1.0))
        if result.degraded:
            self.state.degraded["reasoner"] = result.reason or "degraded answer"
        else:
            self.state.degraded.pop("reasoner", None)
        return float(np.clip(max(det, result.gate), 0.0, 1.0))

    # ------------------------------------------------------------------ the team
    @property
    def pose(self) -> tuple[float, float, float] | None:
        """The pose of the last perceived step (world x, y, yaw)."""
        return self._pose

    @property
    def confirmed_goal(self) -> ConfirmedGoal | None:
        """The goal confirmed by the detector (own or adopted from a teammate), if any."""
        return self.projector.confirmed

    @property
    def lead(self) -> MemoryEntry | None:
        """The remembered instance of the goal this agent heads for, if any."""
        return self._memory_goal

    @property
    def orders(self) -> AgentOrders:
        """What the team told this agent in this step (``follow``)."""
        return self._orders

    def claims(self) -> AgentClaims:
        """What this agent tells its team after perceiving a step (``goalvlm.team.decide``)."""
        lead = self._memory_goal.entry_id if self._memory_goal is not None else None
        return AgentClaims(agent_id=self.agent_id, pose=self._pose, goal=self.projector.confirmed, lead=lead,
                           gave_up=tuple(self._abandoned_goals), exhausted=self.exhausted)

    def see_team(self, trail: np.ndarray | None, close_seen: np.ndarray | None, bodies: np.ndarray | None) -> None:
        """The team's view of this step: where every agent has stood (``trail``, grown by a body in
        ``bodies`` where teammates map each other), and what any agent looked at from up close."""
        self._team_trail = trail
        self._team_close_seen = close_seen
        self._team_bodies = bodies

    def follow(self, orders: AgentOrders) -> None:
        """The team's decision for this agent in this step: adopt a teammate's goal, hold back from a goal or
        a remembered instance a teammate is nearer, and whether the teammates are out of frontiers too."""
        if orders.adopt is not None and self.projector.confirmed is None:
            self.projector.adopt(orders.adopt)
        self._orders = orders

    # ------------------------------------------------------------------ phase 2
    @property
    def target(self) -> Frontier | None:
        """The frontier the agent is heading to (after ``needs_frontier``: the one the team must hold out)."""
        return self._target

    def needs_frontier(self) -> bool:
        approach = self._approach_target()
        if approach is not None:
            return False
        if self._scan_left > 0 or (approach is None and self.state.mode != Mode.EXPLORE):
            return False
        if self._target is None:
            return True
        status = self.controller.status
        if status.gave_up:
            if status.stuck_steps > self.cfg.planning.max_stuck_steps:
                self._blacklist.append(self._target.waypoint)  # cannot get there
            # a cycle-guard give-up only asks for a fresh plan
            self.controller.reset(clear_collisions=False)
            self._target = None
            return True
        if self._arrived(self._target.waypoint):
            self._arrival_steps += 1
            if self._arrival_steps > self.cfg.policy.arrival_look_steps:
                # reached it, looked around, and it is still a frontier: its unknown side cannot be seen from
                # here (a window, under furniture); never offer it again
                self._blacklist.append(self._target.waypoint)
                self._target = None
                return True
            return False
        if self._steps_since_replan >= self.cfg.policy.replan_period_steps:
            return True
        return not self._still_frontier(self._target)

    def propose(self, fused: np.ndarray) -> Proposal:
        """Frontier candidates on the fused map and this agent's utility for each (see module docstring)."""
        self._fused = fused
        if self._team_close_seen is None:
            self._team_close_seen = self.close_seen
        frontiers = self._candidate_frontiers(fused)
        if not frontiers and self._forget_bump_marks():
            # nothing reachable: the agent may be boxed in by its own bump marks (a teammate it bumped into
            # has moved on since); look again without them before calling the map exhausted
            frontiers = self._candidate_frontiers(fused)
        if not frontiers:
            self._last_proposal = None
            return Proposal(self.agent_id, [], np.zeros(0))
        name = self.cfg.policy.name
        if name == "nearest-frontier":
            d = np.array([f.distance_m for f in frontiers])
            proposal = Proposal(self.agent_id, frontiers, 1.0 - d / (d.max() + 1e-6))
        else:
            fc = self.cfg.frontiers
            candidates = keep_candidates(frontiers, fc.max_candidates, keep_nearest=fc.keep_nearest_candidate)
            if name == "random":
                proposal = Proposal(self.agent_id, candidates, self.rng.random(len(candidates)))
            else:
                proposal = self._goalvlm_utilities(candidates)
            if name == "goalvlm" and self.choice_log is not None:
                self._log_choice(frontiers, candidates, proposal)
        self._last_proposal = proposal
        return proposal

    def _log_choice(self, frontiers: list[Frontier], candidates: list[Frontier], proposal: Proposal) -> None:
        kept_scores = self._last_scores
        reasoner = None
        if self.cfg.policy.use_reasoning and self.reasoner is not None:
            scores, _ = self._frontier_scores(frontiers)
            reasoner = None if scores is None else [float(x) for x in scores]
        self._last_scores = kept_scores
        value = self.value_map.score_points(np.array([f.waypoint for f in frontiers], dtype=np.int64))
        index = {id(f): i for i, f in enumerate(frontiers)}
        picked = candidates[int(np.argmax(proposal.utilities))]
        self.choice_log.append(FrontierChoice(
            goal=self.state.goal_text,
            world_xy=[tuple(float(v) for v in self.frame.cell_to_world(*f.waypoint)) for f in frontiers],
            distance_m=[float(f.distance_m) for f in frontiers], reasoner=reasoner,
            value_map=[float(x) for x in value], candidates=[index[id(f)] for f in candidates],
            chosen=index[id(picked)]))

    def _candidate_frontiers(self, fused: np.ndarray) -> list[Frontier]:
        agent_cell = self._agent_cell()
        obstacle = fused[OBSTACLE] > 0.5
        explored = fused[EXPLORED] > 0.5
        trav = traversable_map(obstacle, self._trail(), self.cfg.planning.agent_radius_m, self.res,
                               self.controller.collision)
        trav[agent_cell] = True
        # extract_frontiers marches the agent's distance field over the explored box only (fast)
        frontiers = self._offered(extract_frontiers(obstacle, explored, agent_cell, self.cfg.frontiers, trav, None,
                                                    self.res, max_candidates=0))
        if not frontiers and self._team_close_seen is not None:
            # the map has no frontier left but the goal was not found: cover what was only seen from afar
            close = self._team_close_seen & explored
            frontiers = self._offered(extract_frontiers(obstacle, close, agent_cell, self.cfg.frontiers, trav,
                                                        None, self.res, max_candidates=0))
        return frontiers

    def _offered(self, ranked: list[Frontier]) -> list[Frontier]:
        """Every frontier this agent may go to, ranked by priority: the blacklist is dropped before any K cut
        (cutting first would hand out fewer than K, and could drop the nearest). Nearest frontier (Yamauchi)
        chooses among all of them -- a K cut by priority would make it "the nearest of the big ones" -- the
        other policies among the K best (``keep_candidates``)."""
        return [f for f in ranked if not self._blacklisted(f.waypoint)]

    def _goalvlm_utilities(self, frontiers: list[Frontier]) -> Proposal:
        waypoints = np.array([f.waypoint for f in frontiers], dtype=np.int64)
        v_ucb = self.value_map.score_points(waypoints)
        w = self.cfg.policy.vlm_weight_complement
        s_vlm = None
        backend = ""
        if self.cfg.policy.use_reasoning and self.reasoner is not None:
            s_vlm, backend = self._frontier_scores(frontiers)
        if s_vlm is None:
            utilities = v_ucb
        else:
            # s_vlm is a distribution over the K candidates; scale to [0, 1] like the min-max-normalised UCB
            s = s_vlm / max(float(s_vlm.max()), 1e-9)
            utilities = (1.0 - w) * s + w * v_ucb
        dw = self._distance_weight()
        if dw > 0:
            d = np.array([f.distance_m for f in frontiers])
            scale = self.cfg.policy.distance_scale_m
            # by the farthest candidate, a detour's price depends on what else is on offer; by a fixed scale,
            # it is the same every time (and near candidates differ little, so the semantics choose among them)
            utilities = (1.0 - dw) * utilities + dw * (1.0 - d / (scale if scale else d.max() + 1e-6))
        return Proposal(self.agent_id, frontiers, np.asarray(utilities, dtype=np.float64), backend)

    def _distance_weight(self) -> float:
        """The distance term's weight in the utility: ``start_distance_weight`` until the agent has walked
        ``start_distance_path_m`` in the subtask, ``distance_weight`` after."""
        p = self.cfg.policy
        if p.start_distance_weight is not None and self.subtask_path_m < p.start_distance_path_m:
            return p.start_distance_weight
        return p.distance_weight

    def _frontier_scores(self, frontiers: list[Frontier]) -> tuple[np.ndarray | None, str]:
        places = []
        for f in frontiers:
            fx, fy = self.frame.cell_to_world(*f.waypoint)
            places.append((f.frontier_id, float(fx), float(fy), f.distance_m))
        result = self._reason_about(places)
        if result is None:
            return None, ""
        scores = np.array([result.frontier_scores.get(f.frontier_id, 0.0) for f in frontiers], dtype=np.float64)
        if not np.all(np.isfinite(scores)) or scores.sum() <= 0:
            return None, result.backend
        self._last_scores = dict(result.frontier_scores)
        return scores / scores.sum(), result.backend

    def assign(self, frontier: Frontier | None, utility: float = 0.0) -> None:
        """Take the frontier the team allocated (or ``None`` when there is none).

        Hysteresis: on a periodic replan the agent keeps its current frontier while that is still a candidate
        whose utility is within ``switch_margin`` of the new pick -- switching targets every few steps
        wastes path length (SPL) and explores nothing.
        """
        current = self._target
        if frontier is not None and current is not None and self._last_proposal is not None:
            for f, u in zip(self._last_proposal.frontiers, self._last_proposal.utilities, strict=True):
                if same_frontier(f, current) and float(u) >= utility - self.cfg.policy.switch_margin:
                    frontier, utility = f, float(u)
                    break
        if frontier is not None and (current is None or not same_frontier(frontier, current)):
            self.controller.reset(clear_collisions=False)
            self.planner.reset()
        if current is None or frontier is None or not same_frontier(frontier, current):
            self._arrival_steps = 0
        self._target = frontier
        self._target_utility = utility
        self._steps_since_replan = 0
        self.state.replans += 1
        if frontier is None:
            self.state.frontier_id = None
            self.state.frontier_world = None
        else:
            fx, fy = self.frame.cell_to_world(*frontier.waypoint)
            self.state.frontier_id = frontier.frontier_id
            self.state.frontier_world = (float(fx), float(fy))

    # ------------------------------------------------------------------ phase 3
    def act(self, fused: np.ndarray | None = None) -> Action:
        if self._pose is None:
            raise RuntimeError("perceive() must be called before act()")
        if self.state.mode == Mode.STOP:
            return Action.STOP
        grid = fused if fused is not None else self.map.grid
        obstacle = grid[OBSTACLE] > 0.5
        visited = self._trail()
        rc = self._agent_rc()
        self.controller.update(rc, self._pose[2])
        approach = self._approach_target()
        if approach is not None and (approach[0] == "detector" or self._scan_left == 0):
            # a remembered instance waits for the look-around: turning is free in path length and often
            # confirms a nearer instance of the goal (the memory may hold a farther one, or a wrong one)
            self._scan_left = 0
            action = self._approach(approach, obstacle, visited, rc)
        elif self._scan_left > 0:
            self._scan_left -= 1
            self.state.mode = Mode.EXPLORE
            self.state.why = "looking around before moving"
            action = Action.TURN_LEFT
        else:
            action = self._explore(obstacle, visited, rc)
        if action in (Action.TURN_LEFT, Action.TURN_RIGHT):
            glance = self._glance(rc)
            if glance is not None:
                action = glance
        self.state.last_action = action
        if action == Action.STOP:
            self.state.mode = Mode.STOP
        return action

    def _glance(self, rc: tuple[float, float]) -> Action | None:
        """Instead of a 30-degree turn, look again at a detection of the goal that is not confirmed yet: a
        small turn towards it, so the next frame holds it too (``PolicyConfig.glance_turns``). Confirmation
        needs consecutive detections, and a 30-degree turn moves most things out of the 42-degree view."""
        if self._sighting is None or self.projector.confirmed is not None:
            self._glances = 0
            return None
        if self._glances >= self.cfg.policy.glance_turns:
            return None
        self._glances += 1
        x, y, th = self._pose
        bearing = wrap_angle(math.atan2(self._sighting[1] - y, self._sighting[0] - x) - th)
        self.state.why = "a sighting of the goal: looking again"
        action = Action.TURN_LEFT_S if bearing >= 0 else Action.TURN_RIGHT_S
        return self.controller.record_turn(action, rc, th)

    def _approach_target(self) -> tuple[str, np.ndarray] | None:
        """The goal cells to approach: the confirmed detection, else a remembered instance."""
        confirmed = self.projector.confirmed
        if confirmed is not None:
            rows, cols = confirmed.cells
            return "detector", np.stack([rows, cols], axis=1)
        if self._memory_goal is not None and self._memory_goal.rejected:
            # a teammate sharing this memory got there first and did not find the goal: no second look
            self._drop_lead("memory", rejected=False)
        if self._memory_goal is not None:
            r, c = self.frame.world_to_cell(self._memory_goal.x, self._memory_goal.y)
            return "memory", np.array([[int(r), int(c)]])
        if self._inspect is not None:
            r, c = self.frame.world_to_cell(*self._inspect)
            return "inspect", np.array([[int(r), int(c)]])
        return None

    def _approach(self, target: tuple[str, np.ndarray], obstacle: np.ndarray, visited: np.ndarray,
                  rc: tuple[float, float]) -> Action:
        source, cells = target
        self.state.mode = Mode.APPROACH
        cells = cells[self.frame.in_bounds(cells[:, 0], cells[:, 1])]
        goal = np.zeros(self.frame.shape, np.uint8)
        goal[cells[:, 0], cells[:, 1]] = 1
        near = goal_distance_cells(rc, (cells[:, 0], cells[:, 1])) * self.res
        if source == "detector":
            self.state.goal_source = "detector"
            self.state.goal_world = self.projector.confirmed.centroid_world
            if near <= self._stop_radius():
                if self._anchors_missing():
                    return self._look_for_anchors(obstacle, visited, rc)
                self.state.why = f"confirmed goal {near:.2f} m away: STOP"
                return self.controller.act(rc, self._pose[2], self._agent_cell(), at_goal=True)
        else:
            memory = source == "memory"
            self.state.goal_source = source
            self.state.goal_world = self._memory_goal.xy if memory else self._inspect
            arrival = self.cfg.policy.memory_arrival_radius_m if memory else self.cfg.policy.inspect_radius_m
            if memory and self._orders.hold_memory and near > arrival:
                self.state.why = f"a teammate is nearer the remembered goal ({near:.2f} m from here): looking around"
                return self.controller.act(rc, self._pose[2], self._agent_cell(), at_goal=False)
            if near <= arrival:
                # the remembered instance (or what the description pointed at) should be in view now: look
                # around until the detector confirms the goal
                self._lead_look_steps += 1
                if self._lead_look_steps > self.cfg.policy.memory_look_steps:
                    self._drop_lead(source, rejected=True)
                    self.state.why = f"{source} lead not confirmed up close: explore"
                    self.state.mode = Mode.EXPLORE
                    return self._explore(obstacle, visited, rc)
                self.state.why = f"at {source} lead: looking for confirmation"
                return self.controller.act(rc, self._pose[2], self._agent_cell(), at_goal=False)
        status = self.controller.status
        blocked = status.collided or status.gave_up
        if source == "detector" and blocked and near <= self.cfg.planning.stuck_stop_radius_m:
            # blocked right next to the goal: closer is not possible from here, and this is inside success range
            if self._anchors_missing():
                return self._look_for_anchors(obstacle, visited, rc)
            self.state.why = f"blocked {near:.2f} m from the confirmed goal: STOP"
            return self.controller.act(rc, self._pose[2], self._agent_cell(), at_goal=True)
        if source == "detector" and self._orders.hold_approach:
            self.state.why = f"a teammate is nearer the confirmed goal ({near:.2f} m from here): looking around"
            return self.controller.act(rc, self._pose[2], self._agent_cell(), at_goal=False)
        # plan to free cells within the stop radius of the goal; cells of the object itself are obstacles
        goal_radius = int(self.cfg.planning.stop_radius_m / self.res)
        plan = self.planner.plan(obstacle, visited, self._agent_cell(), goal > 0, collision=self.controller.collision,
                                 goal_radius_cells=goal_radius)
        if not plan.reachable and self._forget_bump_marks():
            # the way may be shut only by bump marks (often a teammate that stood in a doorway and has moved
            # on): plan again without them before giving the goal up, as propose() does for frontiers
            plan = self.planner.plan(obstacle, visited, self._agent_cell(), goal > 0,
                                     collision=self.controller.collision, goal_radius_cells=goal_radius)
        self.state.why = f"approach {source} goal, {near:.2f} m (path {plan.distance_m:.2f} m)"
        if plan.distance_m < self._approach_best - 0.1:
            self._approach_best = plan.distance_m
            self._approach_stall = 0
        else:
            self._approach_stall += 1
        if self._approach_stall > self.cfg.policy.approach_stall_steps or (not plan.reachable and source == "detector"):
            # not getting any closer: a false detection or an unreachable spot; forget it and explore again
            self.state.why = "goal approach stalled: dropped, exploring"
            if source == "detector":
                refuse = self.cfg.policy.refuse_abandoned_within_m
                self._give_up_confirmed_goal(refuse=refuse is not None and near <= refuse)
            else:
                self.projector.reset()
                self._approach_best, self._approach_stall = math.inf, 0
                self._drop_lead(source, rejected=True)
            self.state.mode = Mode.EXPLORE
            return self._explore(obstacle, visited, rc)
        if not plan.reachable and source != "detector":
            # not reachable from here is no evidence against a remembered entry: drop it for this agent only
            self._drop_lead(source, rejected=False)
            self.state.mode = Mode.EXPLORE
            return self._explore(obstacle, visited, rc)
        return self.controller.act(rc, self._pose[2], plan.short_term_goal, at_goal=False)

    def _anchors_missing(self) -> bool:
        """Standing at a confirmed description goal: does the team memory hold none of the landmarks its
        relations name ("above the desk") near it (``GoalConfig.check_relations``)? Another air conditioner of
        the same colour fits the words as well as the one asked for; only its surroundings tell them apart."""
        if not self._goal_anchors:
            return False
        x, y = self.projector.confirmed.centroid_world
        near = self.memory.labels_near(x, y, self.cfg.goal.relation_radius_m)
        return self._goal_anchors.isdisjoint(near)

    def _look_for_anchors(self, obstacle: np.ndarray, visited: np.ndarray, rc: tuple[float, float]) -> Action:
        """At a confirmed goal whose named landmarks the memory does not hold near it: turn on the spot (the
        landmarks are prompted every step) up to ``GoalConfig.relation_look_turns`` times, then refuse it."""
        if self._anchor_look_steps < self.cfg.goal.relation_look_turns:
            self._anchor_look_steps += 1
            self.state.why = f"at the confirmed goal: looking for {sorted(self._goal_anchors)}"
            return self.controller.act(rc, self._pose[2], self._agent_cell(), at_goal=False)
        return self._refuse_confirmed_goal(obstacle, visited, rc)

    def _refuse_confirmed_goal(self, obstacle: np.ndarray, visited: np.ndarray, rc: tuple[float, float]) -> Action:
        """Drop the confirmed goal for good -- its place is refused for this subtask, and given up, so a
        teammate holding it does not hand it back (``Team._share_goal``) -- and explore on."""
        reason = "named landmark not near"
        self.state.goal_rejections[reason] = self.state.goal_rejections.get(reason, 0) + 1
        self._give_up_confirmed_goal(refuse=True)
        self.state.mode = Mode.EXPLORE
        action = self._explore(obstacle, visited, rc)
        self.state.why = f"none of {sorted(self._goal_anchors)} near the confirmed goal: refused; " + self.state.why
        return action

    def _give_up_confirmed_goal(self, refuse: bool) -> None:
        """Forget the confirmed goal: given up (``gave_up_on``), and with ``refuse`` its place is not
        confirmed again in this subtask (``_refused_here``)."""
        centroid = self.projector.confirmed.centroid_world
        self._abandoned_goals.append(centroid)
        if refuse:
            self._refused_goals.append(centroid)
        self.projector.reset()
        self._anchor_look_steps = 0
        self._approach_best, self._approach_stall = math.inf, 0

    def _stop_radius(self) -> float:
        """How close to a confirmed goal is close enough: wider while the agent has hardly walked yet
        (``PlanningConfig.early_stop_*``)."""
        p = self.cfg.planning
        if self.subtask_path_m <= p.early_stop_path_m:
            return max(p.stop_radius_m, p.early_stop_radius_m)
        return p.stop_radius_m

    def gave_up_on(self, goal: ConfirmedGoal) -> bool:
        """Whether this agent dropped ``goal`` (or one in the same place) in this subtask for getting no closer."""
        return self._in_place_of(goal.centroid_world, self._abandoned_goals)

    def _refused_here(self, xy: tuple[float, float]) -> bool:
        """A goal sighting where this agent, stuck near it, dropped a goal in this subtask
        (``PolicyConfig.refuse_abandoned_within_m``)."""
        return self._in_place_of(xy, self._refused_goals)

    def _in_place_of(self, xy: tuple[float, float], places: list[tuple[float, float]]) -> bool:
        """Whether ``xy`` lands in the same place (``GoalConfig.same_place_radius_m``) as one of ``places``."""
        radius = self.cfg.goal.same_place_radius_m
        return any(math.hypot(xy[0] - x, xy[1] - y) <= radius for x, y in places)

    def _forget_bump_marks(self) -> bool:
        """Clear the controller's collision marks; False when there were none to clear."""
        if not self.controller.collision.any():
            return False
        self.controller.collision[:] = False
        self.state.collision_resets += 1
        return True

    def _drop_lead(self, source: str, rejected: bool) -> None:
        """Give up the remembered instance or the description's pointer being approached."""
        self._lead_look_steps = 0
        if source == "memory":
            if rejected:
                self.memory.mark_rejected(self._memory_goal)
                self.state.memory_rejections += 1
            self._leads_dropped.add(self._memory_goal.entry_id)
            self._memory_goal = None
            if self._leads_taken < self.cfg.policy.memory_max_leads:
                self._choose_memory_lead()  # the next remembered instance, if any
        else:
            self._inspect = None

    def _explore(self, obstacle: np.ndarray, visited: np.ndarray, rc: tuple[float, float]) -> Action:
        self.state.mode = Mode.EXPLORE
        self.state.goal_world = None
        target = self._target
        if target is None:
            self._no_frontier_steps += 1
            if self._no_frontier_steps > self.cfg.policy.give_up_no_frontier_steps and not self._second_pass:
                # one more pass before giving up: frontiers skipped earlier may be reachable from elsewhere now
                self._second_pass = True
                self._blacklist = []
                self._no_frontier_steps = 0
            elif self._no_frontier_steps > self.cfg.policy.give_up_no_frontier_steps:
                self.exhausted = True
                if self._orders.teammates_exhausted:
                    self.state.why = "no frontier left and no goal for the whole team: STOP (give up)"
                    return Action.STOP
            self.state.why = "no frontier: scanning"
            return self.controller.act(rc, self._pose[2], self._agent_cell(), at_goal=False)
        self._no_frontier_steps = 0
        if self._arrived(target.waypoint):
            self.state.why = f"at frontier {target.frontier_id}: looking around"
            return self.controller.act(rc, self._pose[2], self._agent_cell(), at_goal=False)
        plan = self.planner.plan(obstacle, visited, self._agent_cell(), target.waypoint,
                                 collision=self.controller.collision)
        if not plan.reachable:
            self._blacklist.append(target.waypoint)
            self._target = None  # re-allocated next step
            self.state.why = "frontier became unreachable"
            return self.controller.act(rc, self._pose[2], self._agent_cell(), at_goal=False)
        self.state.why = (f"explore frontier {target.frontier_id} (U={self._target_utility:.2f}, "
                          f"path {plan.distance_m:.1f} m)")
        return self.controller.act(rc, self._pose[2], plan.short_term_goal, at_goal=False)

    # ------------------------------------------------------------------ helpers
    def _agent_rc(self) -> tuple[float, float]:
        return self.frame.world_to_rc(self._pose[0], self._pose[1])

    def _agent_cell(self) -> tuple[int, int]:
        r, c = self._agent_rc()
        n = self.frame.size_cells
        return (min(max(int(math.floor(r)), 0), n - 1), min(max(int(math.floor(c)), 0), n - 1))

    def _trail(self) -> np.ndarray:
        """Where agents' centres have been, grown by 2 cells so an agent is never boxed in by the inflation
        of its own collision marks (those start ~4 cells ahead, so they still block the way forward)."""
        trail = self.trail if self._team_trail is None else self._team_trail
        grown = dilate_mask(trail, _TRAIL_KERNEL)
        # a bump is newer evidence than having stood nearby: never force cells next to a collision mark free
        near_bump = dilate_mask(self.controller.collision, _BUMP_KERNEL)
        return (grown & ~near_bump) | trail

    def _blacklisted(self, cell: tuple[int, int]) -> bool:
        r = self.cfg.policy.blacklist_radius_m / self.res
        return any(math.hypot(cell[0] - b[0], cell[1] - b[1]) <= r for b in self._blacklist)

    def _arrived(self, cell: tuple[int, int]) -> bool:
        r, c = self._agent_rc()
        return math.hypot(cell[0] + 0.5 - r, cell[1] + 0.5 - c) * self.res <= self.cfg.policy.frontier_arrival_m

    def _still_frontier(self, frontier: Frontier) -> bool:
        """A frontier whose unknown neighbourhood got explored is no longer worth the trip."""
        grid = self._fused if self._fused is not None else self.map.grid
        r, c = frontier.waypoint
        k = 6
        patch = grid[EXPLORED, max(r - k, 0): r + k + 1, max(c - k, 0): c + k + 1]
        return bool((patch < 0.5).any())


def body_kernel(cfg: GoalVLMConfig) -> np.ndarray:
    """The disc an agent's body covers around its centre cell, with 2 cells to spare for mapping noise."""
    radius = int(math.ceil(cfg.planning.agent_radius_m / cfg.mapping.resolution_m)) + 2
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _competes(prompt: str, noun: str) -> bool:
    """Is ``prompt`` another object than ``noun`` -- not the same, a broader ("sink" for "bathroom sink") or a
    narrower ("kitchen sink" for "sink") name of it?"""
    a, b = set(prompt.lower().split()), set(noun.lower().split())
    return not (a <= b or b <= a)


def _best_overlap(det: Detection, others: list[Detection], how: str = "iou") -> tuple[Detection | None, float]:
    """The detection overlapping ``det`` most (the higher score on ties) and that overlap (``_overlap``)."""
    scored = [(_overlap(det, o, how), o.score, i) for i, o in enumerate(others)]
    if not scored:
        return None, 0.0
    overlap, _, i = max(scored, key=lambda t: (t[0], t[1], -t[2]))
    return others[i], overlap


def _best_label_per_mask(detections: list[Detection], min_overlap: float, how: str = "iou") -> list[Detection]:
    """One detection per object: where masks of several prompts overlap, the best-scoring prompt names it."""
    order = sorted(detections, key=lambda d: -d.score)
    kept: list[Detection] = []
    for det in order:
        if all(_overlap(det, k, how) < min_overlap for k in kept):
            kept.append(det)
    return kept


def _overlap(a: Detection, b: Detection, how: str = "iou") -> float:
    """Mask overlap of two detections (``GoalConfig.mask_overlap``: IoU, or the intersection over the smaller
    mask); 0 at once when their boxes (the masks' bounds) do not meet -- most pairs of a frame's detections,
    so a step with dozens of them stays cheap."""
    (ax0, ay0, ax1, ay1), (bx0, by0, bx1, by1) = a.box, b.box
    if ax1 <= bx0 or bx1 <= ax0 or ay1 <= by0 or by1 <= ay0:
        return 0.0
    return _mask_iou(a.mask, b.mask) if how == "iou" else _mask_overlap_of_smaller(a.mask, b.mask)


def _mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    if a.shape != b.shape:
        return 0.0
    union = np.count_nonzero(a | b)
    return np.count_nonzero(a & b) / union if union else 0.0


def _mask_overlap_of_smaller(a: np.ndarray, b: np.ndarray) -> float:
    if a.shape != b.shape:
        return 0.0
    smaller = min(np.count_nonzero(a), np.count_nonzero(b))
    return np.count_nonzero(a & b) / smaller if smaller else 0.0
