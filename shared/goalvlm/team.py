"""One team: every team rule, once, as a pure function from what the agents claim to what the team decides.

After each step's perception every agent publishes its claims (``AgentClaims``: where it stands, the goal
it has confirmed, the remembered instance it heads for, the goals it gave up on, whether it has run out of
frontiers). ``decide`` turns the claims of the whole team into a ``TeamDecision``:

* **one confirmed goal for the team** -- an agent without one adopts the best-scoring goal a teammate
  confirmed, unless it gave that very goal up in this subtask;
* **one approacher** (``CoordinationConfig.single_approacher``) -- of the agents holding the goal only the
  nearest walks to it, the others look around (the team's path counts every step some agent moves);
* **one walker per remembered instance** (``single_memory_approacher``) -- the same for a memory lead;
* **the team gives up together** -- an agent out of frontiers stops only when every teammate is too.

Frontier allocation follows once the agents that need a frontier have proposed (``goalvlm.allocation``).
The in-process ``Team`` below (the evaluator's path) and the fusion broker (the deployed path) both call
``decide`` and ``allocate_team``, and both fold the team's object memory with ``fold_memory``: what is
evaluated is what is deployed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from goalvlm.allocation import allocate_team
from goalvlm.config import CoordinationConfig
from goalvlm.coordination import fuse_maps
from goalvlm.geometry import MapFrame
from goalvlm.goal_projector import ConfirmedGoal
from goalvlm.mapping import OBSTACLE
from goalvlm.memory import MemoryEntry, MemoryOp, ObjectMemory
from goalvlm.planning import IncrementalDilation, body_kernel, dilate_mask


@dataclass(frozen=True)
class AgentClaims:
    """What one agent tells its team after a step's perception (its public, read-only view)."""

    agent_id: int
    pose: tuple[float, float, float] | None
    goal: ConfirmedGoal | None = None  # the goal it has confirmed (or adopted)
    lead: int | None = None  # the memory entry it heads for, by id
    gave_up: tuple[tuple[float, float], ...] = ()  # centroids of the goals it dropped in this subtask
    exhausted: bool = False  # no frontier and no goal left for this agent


@dataclass(frozen=True)
class TeamDecision:
    """What each agent of the team is told to do before it plans its step."""

    adopt: dict[int, ConfirmedGoal] = field(default_factory=dict)  # agent -> a teammate's goal to take
    goal_source: int | None = None  # the agent whose confirmed goal the team shares
    hold_approach: frozenset[int] = frozenset()  # a teammate is nearer the confirmed goal
    hold_memory: frozenset[int] = frozenset()  # a teammate is nearer the same remembered instance
    teammates_exhausted: dict[int, bool] = field(default_factory=dict)  # agent -> every teammate is out

    def for_agent(self, agent_id: int) -> AgentOrders:
        return AgentOrders(adopt=self.adopt.get(agent_id), hold_approach=agent_id in self.hold_approach,
                           hold_memory=agent_id in self.hold_memory,
                           teammates_exhausted=self.teammates_exhausted.get(agent_id, True))


@dataclass(frozen=True)
class AgentOrders:
    """One agent's share of a ``TeamDecision``; ``AgentOrders()`` is what an agent alone is told."""

    adopt: ConfirmedGoal | None = None
    hold_approach: bool = False
    hold_memory: bool = False
    teammates_exhausted: bool = True


def goal_distance_cells(agent_rc: tuple[float, float], cells: tuple[np.ndarray, np.ndarray]) -> float:
    """Straight-line distance (cells) from a continuous ``(row, col)`` to the nearest of a goal's cells."""
    rows, cols = (np.asarray(v) for v in cells)
    if rows.size == 0:
        return math.inf
    return float(np.min(np.hypot(rows + 0.5 - agent_rc[0], cols + 0.5 - agent_rc[1])))


def near_any(xy: tuple[float, float], places, radius_m: float) -> bool:
    """Whether ``xy`` lands in the same place as one of ``places`` (world metres, within ``radius_m``)."""
    return any(math.hypot(xy[0] - x, xy[1] - y) <= radius_m for x, y in places)


def approacher(distances: dict[int, float]) -> int | None:
    """Who walks to a shared target: the agent nearest to it (lowest id on ties); None when nobody can."""
    finite = [(d, aid) for aid, d in distances.items() if math.isfinite(d)]
    return min(finite)[1] if finite else None


def decide(claims: list[AgentClaims], frame: MapFrame, rules: CoordinationConfig, same_place_radius_m: float,
           memory: Mapping[int, MemoryEntry]) -> TeamDecision:
    """The team's decision for one step. ``memory`` is the team's object memory of this step (entry id ->
    entry): where each lead lies now, and whether a teammate has rejected it."""
    team = sorted(claims, key=lambda c: c.agent_id)
    confirmed = [c for c in team if c.goal is not None]
    adopt: dict[int, ConfirmedGoal] = {}
    source = None
    if confirmed:
        holder = max(confirmed, key=lambda c: c.goal.score)
        source, best = holder.agent_id, holder.goal
        for c in team:
            if c.goal is None and not near_any(best.centroid_world, c.gave_up, same_place_radius_m):
                adopt[c.agent_id] = best
    goals = {c.agent_id: c.goal or adopt.get(c.agent_id) for c in team}
    distances = {c.agent_id: goal_distance_cells(frame.world_to_rc(c.pose[0], c.pose[1]), goals[c.agent_id].cells)
                 for c in team if c.pose is not None and goals[c.agent_id] is not None}
    hold_approach: set[int] = set()
    nearest = approacher(distances)
    if rules.single_approacher and nearest is not None:
        hold_approach = {aid for aid in distances if aid != nearest}
    leads: dict[int, dict[int, float]] = {}  # memory entry id -> agent id -> distance (m)
    if rules.single_memory_approacher:
        for c in team:
            entry = memory.get(c.lead) if c.lead is not None else None
            if c.pose is None or goals[c.agent_id] is not None or entry is None or entry.rejected:
                continue
            leads.setdefault(entry.entry_id, {})[c.agent_id] = math.hypot(entry.x - c.pose[0], entry.y - c.pose[1])
    walkers = {approacher(holders) for holders in leads.values()}
    hold_memory = {aid for holders in leads.values() for aid in holders if aid not in walkers}
    out = {c.agent_id: all(o.exhausted for o in team if o.agent_id != c.agent_id) for c in team}
    return TeamDecision(adopt=adopt, goal_source=source, hold_approach=frozenset(hold_approach),
                        hold_memory=frozenset(hold_memory), teammates_exhausted=out)


def clear_bodies(grid: np.ndarray, trail: np.ndarray, body: np.ndarray,
                 dilate: IncrementalDilation | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The team's planning map and where agents' bodies have been: agents see each other and map each other's
    bodies as obstacles, and nothing static can stand within an agent radius of where an agent's centre has
    been, so those cells are cleared (on a copy). ``dilate``: an ``IncrementalDilation`` by ``body`` kept
    from step to step."""
    if dilate is not None and not np.array_equal(dilate.kernel, body):
        raise ValueError(f"the dilation kernel is {dilate.kernel.shape}, the body is {body.shape}")
    bodies = dilate_mask(trail, body) if dilate is None else dilate(trail)
    cleared = grid.copy()
    cleared[OBSTACLE][bodies] = 0.0
    return cleared, bodies


def fold_memory(memory: ObjectMemory, ops: Mapping[int, list[MemoryOp]]) -> set[int]:
    """Apply every agent's memory operations of a step to the team memory, agent by agent in id order (so
    every replica and the broker build the same entries with the same ids); returns the entry ids touched."""
    touched: set[int] = set()
    for agent_id in sorted(ops):
        for op in ops[agent_id]:
            ids = memory.apply(op)
            if op.kind == "add":
                for entry_id in ids:
                    memory.note_sighting(entry_id, agent_id)
            touched |= ids
    return touched


def fold_steps(memory: ObjectMemory, pending: dict[int, list[tuple[int, list[MemoryOp]]]], up_to: int,
               last_seqs: Mapping[int, int]) -> dict[int, int]:
    """Fold the changes agents sent with their updates of every step up to ``up_to`` -- step by step, and in a
    step agent by agent (``fold_memory``), the order the in-process ``Team`` applies them in. ``pending`` is
    agent -> [(step, changes)] not folded yet (what is folded leaves it); ``last_seqs`` the latest step each
    agent reported. Returns, per agent, the step up to which its changes are now in the memory."""
    folded: dict[int, int] = {}
    for seq in sorted({seq for items in pending.values() for seq, _ in items if seq <= up_to}):
        batch = {}
        for aid in sorted(pending):
            items = pending[aid]
            batch[aid] = [op for s, ops in items if s == seq for op in ops]
            pending[aid] = [(s, ops) for s, ops in items if s != seq]
            folded[aid] = max(folded.get(aid, -1), seq)
        fold_memory(memory, batch)
    for aid, seq in last_seqs.items():
        if seq <= up_to:
            folded[aid] = max(folded.get(aid, -1), seq)
    return folded


class Team:
    """N agents in one process (the evaluator's path): max-fused map, team memory, the team rules of
    ``decide`` and the frontier allocation of ``allocate_team``, exactly as the fusion broker runs them."""

    def __init__(self, agents: list, memory: ObjectMemory | None = None, allocation: str = "greedy") -> None:
        if not agents:
            raise ValueError("a team needs at least one agent")
        if memory is not None and any(a.memory is memory for a in agents):
            raise ValueError("each agent works on its own replica of the team memory: pass memory.replica()")
        self.agents = agents
        self.allocation = allocation
        self.memory = memory  # the team memory; each agent works on its own replica of it
        self.fused: np.ndarray | None = None
        self._body_kernel = body_kernel(agents[0].cfg)
        self._bodies = IncrementalDilation(self._body_kernel)

    def start_subtask(self, goal_text: str) -> None:
        for a in self.agents:
            a.start_subtask(goal_text)

    def step(self, observations: list) -> list:
        if len(observations) != len(self.agents):
            raise ValueError(f"{len(observations)} observations for {len(self.agents)} agents")
        for agent, obs in zip(self.agents, observations, strict=True):
            agent.perceive(obs)
        self._sync_memory()
        maps = [a.map.grid for a in self.agents]
        self.fused = fuse_maps(maps) if len(maps) > 1 else maps[0]
        trail = np.logical_or.reduce([a.trail for a in self.agents])
        bodies = None
        if len(self.agents) > 1:
            self.fused, bodies = clear_bodies(self.fused, trail, self._body_kernel, self._bodies)
        close = np.logical_or.reduce([a.close_seen for a in self.agents])
        first = self.agents[0]
        entries = {} if self.memory is None else self.memory.by_id()
        decision = decide([a.claims() for a in self.agents], first.frame, first.cfg.coordination,
                          first.cfg.goal.same_place_radius_m, entries)
        for a in self.agents:
            a.see_team(trail, close, bodies)
            a.follow(decision.for_agent(a.agent_id))
        needing = [a for a in self.agents if a.needs_frontier()]
        if needing:
            proposals = [a.propose(self.fused) for a in needing]
            held = [a.target for a in self.agents if a not in needing and a.target is not None]
            radius = first.cfg.coordination.neighbour_radius_m / first.frame.resolution_m
            picks = allocate_team(proposals, held, self.allocation, radius)
            for agent, (frontier, utility) in zip(needing, picks, strict=True):
                agent.assign(frontier, utility)
        return [a.act(self.fused) for a in self.agents]

    def _sync_memory(self) -> None:
        if self.memory is None:
            return
        ops = {a.agent_id: a.memory.take_ops() for a in self.agents if a.memory is not None}
        if not any(ops.values()):
            return
        touched = fold_memory(self.memory, ops)
        for a in self.agents:
            if a.memory is not None:
                a.memory.refresh_from(self.memory, touched)
