"""One step's perception: the map update, the seen free space, the detections of the goal and the landmark
vocabulary, the goal observation (each mask projected once), the sightings for the team memory and the
value map's update with the step's confidence ``c_t``."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from goalvlm.agent.goal import Goal, best_label_per_mask
from goalvlm.agent.state import AgentObservation, AgentState, count
from goalvlm.appearance import mask_colour
from goalvlm.config import GoalVLMConfig
from goalvlm.geometry import MapFrame, backproject, camera_mount, camera_to_body
from goalvlm.goal_projector import REJECT_ABANDONED, ConfirmedGoal, GoalObservation, GoalProjector
from goalvlm.mapping import EXPLORED, NUM_BASE_CHANNELS, SemanticMap
from goalvlm.memory import ObjectMemory
from goalvlm.perception import BackendUnavailable, Detection, Detector, Reasoner, ReasonRequest
from goalvlm.value_map import ValueMap, ViewRays

TALL = NUM_BASE_CHANNELS  # the map channel of obstacles tall enough to block a line of sight


@dataclass
class Percept:
    """What one step's perception found, for the skills."""

    confirmed: ConfirmedGoal | None = None  # the goal the projector trusts after this step
    sighting: tuple[float, float] | None = None  # an accepted, not yet confirmed detection of the goal
    hints: list[Detection] = field(default_factory=list)  # the goal seen without its head noun (a description)


class Perception:
    """An agent's senses: owns nothing but the labels in view; writes the map, the value map, the projector's
    streak and the memory replica it is given."""

    def __init__(self, cfg: GoalVLMConfig, frame: MapFrame, smap: SemanticMap, value_map: ValueMap,
                 projector: GoalProjector, detector: Detector | None, reasoner: Reasoner | None,
                 memory: ObjectMemory | None, state: AgentState) -> None:
        self.cfg, self.frame, self.map, self.value_map, self.projector = cfg, frame, smap, value_map, projector
        self.detector, self.reasoner, self.memory, self.state = detector, reasoner, memory, state
        self.visible_labels: list[str] = []  # what the last complete step saw besides the goal
        # cells looked at from up close (small objects are only detected there); fused by the team like the map
        self.close_seen = np.zeros(frame.shape, bool)

    def sense(self, obs: AgentObservation, goal: Goal, blockers, refused_here) -> Percept:
        """``blockers(tall)``: the tall cells that may hide the goal; ``refused_here(xy)``: a place where this
        agent gave a goal up for good in this subtask."""
        self.map.update(obs.depth, obs.pose, obs.intrinsics, self._tall_labels(obs),
                        camera_height_m=obs.camera_height_m, elevation_rad=obs.elevation_rad, roll_rad=obs.roll_rad)
        self.map.mark_visited(obs.pose)
        # the frame's view rays serve both cones of this step: seen free space, and the value-map update
        rays = self.value_map.view_rays(obs.depth, obs.pose, obs.intrinsics, camera_height_m=obs.camera_height_m,
                                        elevation_rad=obs.elevation_rad, roll_rad=obs.roll_rad)
        self._mark_seen_free_space(obs, rays)
        detections, complete = self._detect(obs, goal)
        verdict = goal.verify(detections, self.cfg.goal)
        for reason in verdict.rejections:
            count(self.state.goal_rejections, reason)
        best = max(verdict.kept, key=lambda d: d.score, default=None)
        obstacle = self.map.grid[TALL] > 0.5
        goal_obs = None
        if best is not None:
            goal_obs = self.projector.project(best.mask, obs.depth, obs.pose, obs.intrinsics, blockers(obstacle),
                                              camera_height_m=obs.camera_height_m, elevation_rad=obs.elevation_rad,
                                              roll_rad=obs.roll_rad,
                                              walls_crossed_only=self.cfg.goal.wall_check_crossed_only)
        if goal_obs is not None and goal_obs.accepted and refused_here(goal_obs.centroid_world):
            goal_obs = dataclasses.replace(goal_obs, rejected_reason=REJECT_ABANDONED)
        if best is not None:
            self.state.goal_detections += 1
            if goal_obs is None or not goal_obs.accepted:
                count(self.state.goal_rejections, "empty" if goal_obs is None else goal_obs.rejected_reason)
        if best is None and verdict.head_missed:
            # the description was seen but its head noun missed in this frame: neither a confirmation nor
            # evidence against one, so the streak of consistent detections is kept
            confirmed = self.projector.confirmed
        else:
            confirmed = self.projector.observe(best.score if best is not None else 0.0, goal_obs)
        sighting = None
        if confirmed is None and goal_obs is not None and goal_obs.accepted and self.projector.streak_length:
            sighting = goal_obs.centroid_world
        unverified = {id(d) for d in detections if d.prompt == goal.text} - {id(d) for d in verdict.kept}
        # the broader name is asked to check the goal only: it names nothing in memory the vocabulary would not
        named = best_label_per_mask([d for d in detections if id(d) not in unverified
                                     and d.prompt not in goal.check_only],
                                    self.cfg.goal.description_mask_iou, self.cfg.goal.mask_overlap)
        self._remember(named, obs, obstacle, projected={id(best): goal_obs} if best is not None else {})
        if complete:  # else the last labels stand: the view has moved by one step
            self.visible_labels = sorted({d.prompt for d in detections if d.prompt not in (goal.text, goal.head)
                                          and d.prompt not in goal.check_only})
        self.value_map.fuse(self.step_confidence(goal, best), rays, obstacle)
        return Percept(confirmed=confirmed, sighting=sighting, hints=verdict.hints)

    def _tall_labels(self, obs: AgentObservation) -> np.ndarray:
        """Per-pixel semantic label 0 for points at least ``tall_obstacle_min_m`` above the floor, else -1."""
        intr = obs.intrinsics
        h, e, r = camera_mount(self.cfg.camera, obs.camera_height_m, obs.elevation_rad, obs.roll_rad)
        depth = np.nan_to_num(obs.depth, nan=0.0, posinf=0.0)
        if r != 0.0:
            height = camera_to_body(backproject(depth, intr), h, e, r)[..., 2]
        else:  # the common level camera: one row factor
            v = (np.arange(intr.height, dtype=np.float32)[:, None] - np.float32(intr.cy)) / np.float32(intr.fz)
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

    def _detect(self, obs: AgentObservation, goal: Goal) -> tuple[list[Detection], bool]:
        """This frame's detections, and whether they answer every prompt of the step (False: the landmark
        vocabulary was left out, see ``landmark_every_steps``)."""
        if self.detector is None or (obs.rgb is None and obs.ground_truth is None):
            return [], True
        goal_prompts = goal.prompts()
        landmarks = []
        if self.memory is not None or self.cfg.goal.reject_competitors:
            landmarks = [p for p in self.cfg.policy.landmark_vocabulary if p not in goal_prompts]
        every = self.cfg.policy.landmark_every_steps
        with_landmarks = bool(landmarks) and (self.state.steps - 1) % every == 0
        threshold = self.cfg.goal.detection_threshold
        try:
            dets = self.detector.detect(obs.rgb, goal_prompts + (landmarks if with_landmarks else []), threshold,
                                        obs.ground_truth)
            if landmarks and not with_landmarks and any(d.prompt == goal.text for d in dets):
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
                                                  camera_height_m=obs.camera_height_m,
                                                  elevation_rad=obs.elevation_rad, roll_rad=obs.roll_rad)
            if goal_obs is None or not goal_obs.accepted:
                continue
            x, y = goal_obs.centroid_world
            colour = mask_colour(obs.rgb, det.mask) if with_colour else None
            self.memory.add(det.prompt, x, y, min(1.0, float(det.score)), step=obs.step, colour=colour)

    def step_confidence(self, goal: Goal, best_goal: Detection | None) -> float:
        """``c_t``: the reasoner's gate (is the target plausibly here) or, without reasoning, the detector."""
        det = 0.0 if best_goal is None else float(best_goal.score)
        if (self.cfg.policy.name != "goalvlm" or not self.cfg.policy.use_reasoning or self.reasoner is None
                or self.cfg.value_map.confidence == "detector"):
            return float(np.clip(det, 0.0, 1.0))
        try:
            result = self.reasoner.reason(ReasonRequest(goal=goal.text, frontiers=[],
                                                        visible_labels=self.visible_labels))
        except BackendUnavailable as exc:
            self.state.degraded["reasoner"] = str(exc) or "unavailable"
            return float(np.clip(det, 0.0, 1.0))
        if result.degraded:
            self.state.degraded["reasoner"] = result.reason or "degraded answer"
        else:
            self.state.degraded.pop("reasoner", None)
        return float(np.clip(max(det, result.gate), 0.0, 1.0))
