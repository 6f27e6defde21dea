"""The two skills that walk up to something: a confirmed goal (``ApproachGoal``), and a lead -- a
remembered instance of the goal or the place a description pointed at (``FollowLead``).

Both plan with FMM to the free cells within the stop radius of the target's cells and give up when they
get no closer for ``approach_stall_steps`` (``Progress``, one per agent: a lead that turns into a confirmed
goal keeps its count).
"""

from __future__ import annotations

import math

import numpy as np

from goalvlm.agent.skills import StepContext, Tick, failed, running
from goalvlm.agent.state import AgentState, Mode, count
from goalvlm.goal_projector import ConfirmedGoal, GoalProjector
from goalvlm.memory import MemoryEntry, ObjectMemory
from goalvlm.team import goal_distance_cells, near_any

# a step of the approach counts as progress only when the plan got at least this much shorter
PROGRESS_M = 0.1


class Progress:
    """How close an approach has come: the best path distance, and the steps since it last improved."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.best_m = math.inf
        self.stall = 0

    def update(self, distance_m: float) -> None:
        if distance_m < self.best_m - PROGRESS_M:
            self.best_m, self.stall = distance_m, 0
        else:
            self.stall += 1


def goal_mask(ctx: StepContext, cells: np.ndarray) -> tuple[np.ndarray, float]:
    """The target's cells as a planner goal, and how far (m, straight line) the agent stands from them."""
    cells = cells[ctx.frame.in_bounds(cells[:, 0], cells[:, 1])]
    goal = np.zeros(ctx.frame.shape, np.uint8)
    goal[cells[:, 0], cells[:, 1]] = 1
    return goal, goal_distance_cells(ctx.rc, (cells[:, 0], cells[:, 1])) * ctx.frame.resolution_m


def plan_to(ctx: StepContext, goal: np.ndarray):
    """A plan to the free cells within the stop radius of ``goal`` (cells of the object itself are
    obstacles); when nothing is reachable the bump marks are forgotten and the plan made again (the way may
    be shut only by them -- often a teammate that stood in a doorway and has moved on)."""
    radius = int(ctx.cfg.planning.stop_radius_m / ctx.frame.resolution_m)
    plan = ctx.planner.plan(ctx.obstacle, ctx.visited, ctx.cell, goal > 0, collision=ctx.controller.collision,
                            goal_radius_cells=radius)
    if not plan.reachable and ctx.forget_bump_marks():
        plan = ctx.planner.plan(ctx.obstacle, ctx.visited, ctx.cell, goal > 0, collision=ctx.controller.collision,
                                goal_radius_cells=radius)
    return plan


class ApproachGoal:
    """Walk to the confirmed goal and STOP within the stop radius; refuse it where the landmarks its
    relations name are not near (``GoalConfig.check_relations``); drop it when the approach stalls."""

    name = "approach goal"

    def __init__(self, projector: GoalProjector, memory: ObjectMemory | None, progress: Progress,
                 relation_radius_m: float) -> None:
        self.projector, self.memory, self.progress = projector, memory, progress
        self.relation_radius_m = relation_radius_m
        self.anchors: frozenset[str] = frozenset()
        self.anchor_looks = 0  # turns taken at the confirmed goal looking for them
        # confirmed goals given up in this subtask: not adopted from a teammate again (the teammate holding it
        # walks there instead of waiting on an agent that is stuck); refused ones are not confirmed again
        self.abandoned: list[tuple[float, float]] = []
        self.refused: list[tuple[float, float]] = []

    def reset(self, anchors: frozenset[str] = frozenset()) -> None:
        self.anchors = anchors
        self.anchor_looks = 0
        self.abandoned, self.refused = [], []
        self.progress.reset()  # the approach shared with the leads starts afresh with the subtask

    def applicable(self) -> bool:
        return self.projector.confirmed is not None

    def gave_up_on(self, goal: ConfirmedGoal, radius_m: float) -> bool:
        return near_any(goal.centroid_world, self.abandoned, radius_m)

    def refused_here(self, xy: tuple[float, float], radius_m: float) -> bool:
        return near_any(xy, self.refused, radius_m)

    def tick(self, ctx: StepContext) -> Tick:
        confirmed = self.projector.confirmed
        rows, cols = confirmed.cells
        goal, near = goal_mask(ctx, np.stack([rows, cols], axis=1))
        ctx.state.mode = Mode.APPROACH
        ctx.state.goal_source = "detector"
        ctx.state.goal_world = confirmed.centroid_world
        p = ctx.cfg.planning
        status = ctx.controller.status
        if near <= stop_radius(ctx):
            return self._at_goal(ctx, f"confirmed goal {near:.2f} m away: STOP")
        if (status.collided or status.gave_up) and near <= p.stuck_stop_radius_m:
            # blocked right next to the goal: closer is not possible from here, and this is inside success range
            return self._at_goal(ctx, f"blocked {near:.2f} m from the confirmed goal: STOP")
        if ctx.orders.hold_approach:
            ctx.state.why = f"a teammate is nearer the confirmed goal ({near:.2f} m from here): looking around"
            return running(ctx.look_around(), ctx.state.why)
        plan = plan_to(ctx, goal)
        ctx.state.why = f"approach detector goal, {near:.2f} m (path {plan.distance_m:.2f} m)"
        self.progress.update(plan.distance_m)
        if self.progress.stall > ctx.cfg.policy.approach_stall_steps or not plan.reachable:
            # not getting any closer: a false detection or an unreachable spot; forget it and explore again
            refuse = ctx.cfg.policy.refuse_abandoned_within_m
            self.give_up(refuse=refuse is not None and near <= refuse)
            return failed("goal approach stalled: dropped")
        return running(ctx.steer(plan.short_term_goal), ctx.state.why)

    def _at_goal(self, ctx: StepContext, why: str) -> Tick:
        if not self._anchors_missing():
            ctx.state.why = why
            return running(ctx.stop(), why)
        # none of the landmarks its relations name is remembered near it: turn on the spot (the landmarks are
        # prompted every step) up to relation_look_turns times, then refuse it
        if self.anchor_looks < ctx.cfg.goal.relation_look_turns:
            self.anchor_looks += 1
            ctx.state.why = f"at the confirmed goal: looking for {sorted(self.anchors)}"
            return running(ctx.look_around(), ctx.state.why)
        count(ctx.state.goal_rejections, "named landmark not near")
        self.give_up(refuse=True)
        return failed(f"none of {sorted(self.anchors)} near the confirmed goal: refused")

    def _anchors_missing(self) -> bool:
        """Does the team memory hold none of the landmarks the goal's relations name near it? Another air
        conditioner of the same colour fits the words as well as the one asked for; only its surroundings
        tell them apart."""
        if not self.anchors:
            return False
        x, y = self.projector.confirmed.centroid_world
        return self.anchors.isdisjoint(self.memory.labels_near(x, y, self.relation_radius_m))

    def give_up(self, refuse: bool) -> None:
        """Forget the confirmed goal: given up (a teammate's is not adopted), and with ``refuse`` its place is
        not confirmed again in this subtask."""
        centroid = self.projector.confirmed.centroid_world
        self.abandoned.append(centroid)
        if refuse:
            self.refused.append(centroid)
        self.projector.reset()
        self.anchor_looks = 0
        self.progress.reset()


class FollowLead:
    """Walk to a lead -- a remembered instance of the goal (``PolicyConfig.memory_*``), or where a description
    was detected without its head noun (usually the thing it is "on" or "next to": ``inspect_*``) -- and look
    around there until the goal is confirmed; a lead not confirmed up close is rejected and the next one
    taken, up to ``memory_max_leads`` per subtask."""

    name = "follow lead"

    def __init__(self, memory: ObjectMemory | None, projector: GoalProjector, progress: Progress,
                 use_memory: bool, max_leads: int, colour_weight: float) -> None:
        self.memory, self.projector, self.progress, self.use_memory = memory, projector, progress, use_memory
        self.max_leads, self.colour_weight = max_leads, colour_weight
        self.goal_text = ""
        self.lead: MemoryEntry | None = None
        self.leads_taken = 0  # remembered instances walked to in this subtask
        self.dropped: set[int] = set()  # entry ids rejected or found unreachable in this subtask
        self.looks = 0  # steps spent looking around at the lead
        self.inspect: tuple[float, float] | None = None
        self.inspected: list[tuple[float, float]] = []

    def reset(self, goal_text: str = "") -> None:
        self.goal_text = goal_text
        self.lead = None
        self.looks = 0
        self.leads_taken = 0
        self.dropped.clear()
        self.inspect = None
        self.inspected = []

    def choose_lead(self) -> bool:
        """Take the best remembered instance of the goal not dropped in this subtask: the best match
        (similarity x score); for a description with no match, the best instance of its head noun by the
        labels it names near each (``ObjectMemory.head_noun_ranked``) -- the detector scores the head noun
        alone, so among several instances the surroundings tell which one the description means."""
        if self.memory is None or not self.use_memory:
            return False
        ranked = [e for _, e in self.memory.ranked(self.goal_text) if e.entry_id not in self.dropped]
        if not ranked:
            ranked = [e for _, e in self.memory.head_noun_ranked(self.goal_text, self.colour_weight)
                      if e.entry_id not in self.dropped]
        if not ranked:
            return False
        self.lead = ranked[0]
        self.leads_taken += 1
        return True

    def refresh(self, state: AgentState) -> None:
        """A lead a teammate rejected (the team memory says so) is dropped: no second look."""
        if self.lead is not None and self.lead.rejected:
            self.drop(state, rejected=False)

    def applicable(self) -> bool:
        return self.lead is not None or self.inspect is not None

    def consider(self, xy: tuple[float, float], pose: tuple[float, float, float], radius_m: float,
                 skip_radius_m: float) -> bool:
        """Inspect the place a description hint lies at, unless it was looked at closely already; True when
        the agent will walk there."""
        if any(math.hypot(xy[0] - ix, xy[1] - iy) <= skip_radius_m for ix, iy in self.inspected):
            return False
        self.inspected.append(xy)
        if math.hypot(xy[0] - pose[0], xy[1] - pose[1]) <= radius_m:
            return False
        self.inspect = xy
        self.looks = 0
        self.progress.reset()
        return True

    def tick(self, ctx: StepContext) -> Tick:
        memory = self.lead is not None
        source = "memory" if memory else "inspect"
        xy = self.lead.xy if memory else self.inspect
        r, c = ctx.frame.world_to_cell(*xy)
        goal, near = goal_mask(ctx, np.array([[int(r), int(c)]]))
        ctx.state.mode = Mode.APPROACH
        ctx.state.goal_source = source
        ctx.state.goal_world = xy
        pc = ctx.cfg.policy
        arrival = pc.memory_arrival_radius_m if memory else pc.inspect_radius_m
        if memory and ctx.orders.hold_memory and near > arrival:
            ctx.state.why = f"a teammate is nearer the remembered goal ({near:.2f} m from here): looking around"
            return running(ctx.look_around(), ctx.state.why)
        if near <= arrival:
            # the remembered instance (or what the description pointed at) should be in view now: look around
            # until the detector confirms the goal
            self.looks += 1
            if self.looks > pc.memory_look_steps:
                self.drop(ctx.state, rejected=True)
                return failed(f"{source} lead not confirmed up close")
            ctx.state.why = f"at {source} lead: looking for confirmation"
            return running(ctx.look_around(), ctx.state.why)
        plan = plan_to(ctx, goal)
        ctx.state.why = f"approach {source} goal, {near:.2f} m (path {plan.distance_m:.2f} m)"
        self.progress.update(plan.distance_m)
        if self.progress.stall > pc.approach_stall_steps:
            self.projector.reset()
            self.progress.reset()
            self.drop(ctx.state, rejected=True)
            return failed("lead approach stalled: dropped")
        if not plan.reachable:
            # not reachable from here is no evidence against a remembered entry: drop it for this agent only
            self.drop(ctx.state, rejected=False)
            return failed(f"{source} lead unreachable")
        return running(ctx.steer(plan.short_term_goal), ctx.state.why)

    def drop(self, state: AgentState, rejected: bool) -> None:
        """Give up the remembered instance (then take the next one, within ``memory_max_leads``), or the
        description's pointer."""
        self.looks = 0
        if self.lead is None:
            self.inspect = None
            return
        if rejected:
            self.memory.mark_rejected(self.lead)
            state.memory_rejections += 1
        self.dropped.add(self.lead.entry_id)
        self.lead = None
        if self.leads_taken < self.max_leads:
            self.choose_lead()  # the next remembered instance, if any


def stop_radius(ctx: StepContext) -> float:
    """How close to a confirmed goal is close enough: wider while the agent has hardly walked yet
    (``PlanningConfig.early_stop_*``)."""
    p = ctx.cfg.planning
    if ctx.subtask_path_m <= p.early_stop_path_m:
        return max(p.stop_radius_m, p.early_stop_radius_m)
    return p.stop_radius_m
