"""Exploring a frontier: the skill that holds the frontier the team allocated, asks for a new one when it
is reached, explored, unreachable or due for a replan, and gives up when no frontier is left."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from goalvlm.actions import Action
from goalvlm.agent.scorers import FrontierScorer, Situation
from goalvlm.agent.skills import StepContext, Tick, running
from goalvlm.agent.state import AgentState, Mode
from goalvlm.allocation import Proposal, same_frontier
from goalvlm.config import GoalVLMConfig
from goalvlm.frontiers import Frontier, FrontierTracker
from goalvlm.geometry import MapFrame
from goalvlm.mapping import EXPLORED, OBSTACLE
from goalvlm.planning import Controller, IncrementalDilation, Planner, agent_radius_cells, disk_kernel, traversable_map

# a frontier whose unknown cells within this many cells of its waypoint got explored is no longer worth it
STILL_FRONTIER_CELLS = 6


class Explore:
    name = "explore"

    def __init__(self, cfg: GoalVLMConfig, frame: MapFrame, scorer: FrontierScorer, controller: Controller,
                 planner: Planner, state: AgentState, own_map: Callable[[], np.ndarray]) -> None:
        self.cfg, self.frame, self.scorer = cfg, frame, scorer
        self.controller, self.planner, self.state, self.own_map = controller, planner, state, own_map
        self.target: Frontier | None = None
        self.target_utility = 0.0
        self.steps_since_replan = 0
        self.no_frontier_steps = 0
        self.arrival_steps = 0
        self.second_pass = False
        self.blacklist: list[tuple[int, int]] = []  # waypoints reached or given up on: not offered again
        self.exhausted = False  # no frontier, no goal: this agent has nothing left to do
        self.last_proposal: Proposal | None = None
        self.fused: np.ndarray | None = None  # the map of the last proposal
        # one per map the frontiers are read from: each recomputes only where its map changed since last time
        self.frontiers = FrontierTracker()
        self.close_frontiers = FrontierTracker()
        self.inflate = IncrementalDilation(disk_kernel(agent_radius_cells(cfg.planning.agent_radius_m,
                                                                        frame.resolution_m)))

    def reset(self) -> None:
        self.target = None
        self.steps_since_replan = 0
        self.no_frontier_steps = 0
        self.blacklist = []
        self.second_pass = False
        self.exhausted = False

    def on_step(self) -> None:
        self.steps_since_replan += 1

    # ------------------------------------------------------------------ frontiers
    def needs_frontier(self, rc: tuple[float, float]) -> bool:
        if self.target is None:
            return True
        status = self.controller.status
        if status.gave_up:
            if status.stuck_steps > self.cfg.planning.max_stuck_steps:
                self.blacklist.append(self.target.waypoint)  # cannot get there
            # a cycle-guard give-up only asks for a fresh plan
            self.controller.reset(clear_collisions=False)
            self.target = None
            return True
        if self._arrived(self.target.waypoint, rc):
            self.arrival_steps += 1
            if self.arrival_steps > self.cfg.policy.arrival_look_steps:
                # reached it, looked around, and it is still a frontier: its unknown side cannot be seen from
                # here (a window, under furniture); never offer it again
                self.blacklist.append(self.target.waypoint)
                self.target = None
                return True
            return False
        if self.steps_since_replan >= self.cfg.policy.replan_period_steps:
            return True
        return not self._still_frontier(self.target)

    def propose(self, fused: np.ndarray, cell: tuple[int, int], visited: Callable[[], np.ndarray],
                close_seen: np.ndarray, forget_bump_marks: Callable[[], bool], situation: Situation) -> Proposal:
        """Frontier candidates on the fused map and this agent's utility for each (the scorer's)."""
        self.fused = fused
        frontiers = self._candidates(fused, cell, visited(), close_seen)
        if not frontiers and forget_bump_marks():
            # nothing reachable: the agent may be boxed in by its own bump marks (a teammate it bumped into
            # has moved on since); look again without them before calling the map exhausted
            frontiers = self._candidates(fused, cell, visited(), close_seen)
        if not frontiers:
            self.last_proposal = None
            return Proposal(situation.agent_id, [], np.zeros(0))
        self.last_proposal = self.scorer.score(frontiers, situation)
        return self.last_proposal

    def _candidates(self, fused: np.ndarray, cell: tuple[int, int], visited: np.ndarray,
                    close_seen: np.ndarray) -> list[Frontier]:
        obstacle = fused[OBSTACLE] > 0.5
        explored = fused[EXPLORED] > 0.5
        trav = traversable_map(obstacle, visited, self.cfg.planning.agent_radius_m, self.frame.resolution_m,
                               self.controller.collision, self.inflate)
        trav[cell] = True
        # the trackers march the agent's distance field over the explored box only (fast); the
        # blacklist is dropped before any K cut (cutting first would hand out fewer than K)
        frontiers = self._offered(self.frontiers.extract(obstacle, explored, cell, self.cfg.frontiers, trav, None,
                                                         self.frame.resolution_m, max_candidates=0))
        if not frontiers:
            # the map has no frontier left but the goal was not found: cover what was only seen from afar
            frontiers = self._offered(self.close_frontiers.extract(obstacle, close_seen & explored, cell,
                                                                   self.cfg.frontiers, trav, None,
                                                                   self.frame.resolution_m, max_candidates=0))
        return frontiers

    def _offered(self, ranked: list[Frontier]) -> list[Frontier]:
        return [f for f in ranked if not self._blacklisted(f.waypoint)]

    def assign(self, frontier: Frontier | None, utility: float = 0.0) -> None:
        """Take the frontier the team allocated (or ``None`` when there is none).

        Hysteresis: on a periodic replan the agent keeps its current frontier while that is still a candidate
        whose utility is within ``switch_margin`` of the new pick -- switching targets every few steps
        wastes path length (SPL) and explores nothing.
        """
        current = self.target
        if frontier is not None and current is not None and self.last_proposal is not None:
            for f, u in zip(self.last_proposal.frontiers, self.last_proposal.utilities, strict=True):
                if same_frontier(f, current) and float(u) >= utility - self.cfg.policy.switch_margin:
                    frontier, utility = f, float(u)
                    break
        if frontier is not None and (current is None or not same_frontier(frontier, current)):
            self.controller.reset(clear_collisions=False)
            self.planner.reset()
        if current is None or frontier is None or not same_frontier(frontier, current):
            self.arrival_steps = 0
        self.target = frontier
        self.target_utility = utility
        self.steps_since_replan = 0
        self.state.replans += 1
        if frontier is None:
            self.state.frontier_id = None
            self.state.frontier_world = None
        else:
            fx, fy = self.frame.cell_to_world(*frontier.waypoint)
            self.state.frontier_id = frontier.frontier_id
            self.state.frontier_world = (float(fx), float(fy))

    # ------------------------------------------------------------------ the skill
    def tick(self, ctx: StepContext) -> Tick:
        ctx.state.mode = Mode.EXPLORE
        ctx.state.goal_world = None
        target = self.target
        if target is None:
            self.no_frontier_steps += 1
            patience = self.cfg.policy.give_up_no_frontier_steps
            if self.no_frontier_steps > patience and not self.second_pass:
                # one more pass before giving up: frontiers skipped earlier may be reachable from elsewhere now
                self.second_pass = True
                self.blacklist = []
                self.no_frontier_steps = 0
            elif self.no_frontier_steps > patience:
                self.exhausted = True
                if ctx.orders.teammates_exhausted:
                    ctx.state.why = "no frontier left and no goal for the whole team: STOP (give up)"
                    return running(Action.STOP, ctx.state.why)
            ctx.state.why = "no frontier: scanning"
            return running(ctx.look_around(), ctx.state.why)
        self.no_frontier_steps = 0
        if self._arrived(target.waypoint, ctx.rc):
            ctx.state.why = f"at frontier {target.frontier_id}: looking around"
            return running(ctx.look_around(), ctx.state.why)
        plan = ctx.planner.plan(ctx.obstacle, ctx.visited, ctx.cell, target.waypoint,
                                collision=ctx.controller.collision)
        if not plan.reachable:
            self.blacklist.append(target.waypoint)
            self.target = None  # re-allocated next step
            ctx.state.why = "frontier became unreachable"
            return running(ctx.look_around(), ctx.state.why)
        ctx.state.why = (f"explore frontier {target.frontier_id} (U={self.target_utility:.2f}, "
                         f"path {plan.distance_m:.1f} m)")
        return running(ctx.steer(plan.short_term_goal), ctx.state.why)

    # ------------------------------------------------------------------ helpers
    def _blacklisted(self, cell: tuple[int, int]) -> bool:
        r = self.cfg.policy.blacklist_radius_m / self.frame.resolution_m
        return any(math.hypot(cell[0] - b[0], cell[1] - b[1]) <= r for b in self.blacklist)

    def _arrived(self, cell: tuple[int, int], rc: tuple[float, float]) -> bool:
        radius = self.cfg.policy.frontier_arrival_m
        return math.hypot(cell[0] + 0.5 - rc[0], cell[1] + 0.5 - rc[1]) * self.frame.resolution_m <= radius

    def _still_frontier(self, frontier: Frontier) -> bool:
        """A frontier whose unknown neighbourhood got explored is no longer worth the trip."""
        grid = self.fused if self.fused is not None else self.own_map()
        r, c = frontier.waypoint
        k = STILL_FRONTIER_CELLS
        patch = grid[EXPLORED, max(r - k, 0): r + k + 1, max(c - k, 0): c + k + 1]
        return bool((patch < 0.5).any())
