"""The skill interface, the per-step context every skill reads, and the two small skills.

A skill (in the manner of Nav2's behaviours) owns its counters and answers three calls: ``applicable()``
-- has it something to do now; ``tick(ctx)`` -- the step's action with ``RUNNING``, ``SUCCEEDED`` or
``FAILED`` and a reason; ``reset()`` -- a new subtask. ``FAILED`` carries no action: the arbiter then
explores (``agent.NavigationAgent.act``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from goalvlm.actions import Action
from goalvlm.agent.state import AgentState, Mode
from goalvlm.config import GoalVLMConfig
from goalvlm.geometry import MapFrame, wrap_angle
from goalvlm.planning import Controller, Planner
from goalvlm.team import AgentOrders


class Status(StrEnum):
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"


@dataclass(frozen=True)
class Tick:
    status: Status
    action: Action | None
    reason: str


def running(action: Action, reason: str) -> Tick:
    return Tick(Status.RUNNING, action, reason)


def failed(reason: str) -> Tick:
    return Tick(Status.FAILED, None, reason)


@dataclass
class StepContext:
    """Everything a skill reads in one step, built once by the agent (and the body it acts through)."""

    cfg: GoalVLMConfig
    frame: MapFrame
    pose: tuple[float, float, float]
    rc: tuple[float, float]  # the agent's continuous map cell
    cell: tuple[int, int]
    grid: np.ndarray  # the (fused) map the step plans on
    obstacle: np.ndarray
    visited: np.ndarray  # cells the planner forces free (the team's trail, grown)
    state: AgentState
    controller: Controller
    planner: Planner
    orders: AgentOrders
    subtask_path_m: float

    def look_around(self) -> Action:
        """Turn on the spot (the controller's look-around) instead of walking."""
        return self.controller.act(self.rc, self.pose[2], self.cell, at_goal=False)

    def stop(self) -> Action:
        return self.controller.act(self.rc, self.pose[2], self.cell, at_goal=True)

    def steer(self, short_term_goal: tuple[int, int]) -> Action:
        return self.controller.act(self.rc, self.pose[2], short_term_goal, at_goal=False)

    def forget_bump_marks(self) -> bool:
        return forget_bump_marks(self.controller, self.state)

    def arrived(self, cell: tuple[int, int], radius_m: float) -> bool:
        r, c = self.rc
        return math.hypot(cell[0] + 0.5 - r, cell[1] + 0.5 - c) * self.frame.resolution_m <= radius_m


def forget_bump_marks(controller: Controller, state: AgentState) -> bool:
    """Clear the controller's collision marks; False when there were none to clear."""
    if not controller.collision.any():
        return False
    controller.collision[:] = False
    state.collision_resets += 1
    return True


class StartScan:
    """A full turn on the spot at the start of every subtask (``PolicyConfig.start_scan_turns``): a target in
    view of where the team stands is found before anyone moves, and turning costs steps, not path length."""

    name = "start scan"

    def __init__(self, turns: int) -> None:
        self.turns = turns
        self.left = 0

    def reset(self) -> None:
        self.left = self.turns

    def cancel(self) -> None:
        self.left = 0

    def applicable(self) -> bool:
        return self.left > 0

    def tick(self, ctx: StepContext) -> Tick:
        self.left -= 1
        ctx.state.mode = Mode.EXPLORE
        ctx.state.why = "looking around before moving"
        return Tick(Status.SUCCEEDED if self.left == 0 else Status.RUNNING, Action.TURN_LEFT, ctx.state.why)


class Glance:
    """Instead of a 30-degree turn, look again at a detection of the goal that is not confirmed yet: a small
    turn towards it, so the next frame holds it too (``PolicyConfig.glance_turns``). Confirmation needs
    consecutive detections, and a 30-degree turn moves most things out of the 42-degree view."""

    name = "glance"

    def __init__(self, turns: int) -> None:
        self.turns = turns
        self.glances = 0  # glances in a row
        self.sighting: tuple[float, float] | None = None

    def reset(self) -> None:
        self.sighting = None

    def applicable(self, action: Action, confirmed: bool) -> bool:
        """Whether this step's 30-degree turn becomes a glance (``sighting`` is set by each perception)."""
        if action not in (Action.TURN_LEFT, Action.TURN_RIGHT):
            return False
        if self.sighting is None or confirmed:
            self.glances = 0
            return False
        return self.glances < self.turns

    def tick(self, ctx: StepContext) -> Tick:
        self.glances += 1
        x, y, th = ctx.pose
        bearing = wrap_angle(math.atan2(self.sighting[1] - y, self.sighting[0] - x) - th)
        ctx.state.why = "a sighting of the goal: looking again"
        action = Action.TURN_LEFT_S if bearing >= 0 else Action.TURN_RIGHT_S
        return running(ctx.controller.record_turn(action, ctx.rc, th), ctx.state.why)
