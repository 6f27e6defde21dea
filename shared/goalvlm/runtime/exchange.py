"""Conversions between the policy's objects and the bus messages of the distributed runtime (pure).

* map updates: every step an agent sends the bounding window of what changed since its previous update
  (an empty window when nothing did, so the broker still learns the agent's step), the whole map first
  and after a broker restart;
* frontiers: the broker reconstructs ``Frontier`` objects from ``FrontierUtility`` rows so it can run the
  same ``policy.allocate_team`` as the in-process ``Team``; agents map an assignment back to one of their
  own proposed frontiers.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from goalvlm.allocation import Proposal
from goalvlm.frontiers import Frontier
from goalvlm.geometry import MapFrame
from goalvlm.goal_projector import ConfirmedGoal
from goalvlm.mapping import NUM_BASE_CHANNELS
from goalvlm.memory import MemoryEntry, MemoryOp, ObjectMemory
from goalvlm.messages import (
    AgentState,
    AssignedFrontier,
    FrontierUtilities,
    FrontierUtility,
    MapUpdate,
    MemoryChange,
    MemoryRecord,
    Pose2D,
    SharedGoal,
    TeamClaims,
    TeamOrders,
)
from goalvlm.team import AgentClaims, AgentOrders, TeamDecision

BASE_CHANNEL_NAMES = ["obstacle", "explored", "visited"]


def channel_names(num_channels: int) -> list[str]:
    extra = max(0, num_channels - NUM_BASE_CHANNELS)
    return BASE_CHANNEL_NAMES[:num_channels] + [f"semantic_{k}" for k in range(extra)]


# an agent's map travels with two more channels the team fuses like the map (max = or): the cells it has
# looked at from up close, and the cells its centre has stood on
TEAM_CHANNEL_NAMES = ["close_seen", "trail"]


def with_team_channels(grid: np.ndarray, close_seen: np.ndarray, trail: np.ndarray) -> np.ndarray:
    return np.concatenate([grid, close_seen[None].astype(grid.dtype), trail[None].astype(grid.dtype)])


def split_team_channels(channels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(map, close_seen, trail)`` of a map with the team channels last."""
    return channels[:-2], channels[-2] > 0.5, channels[-1] > 0.5


def map_update(agent_id: int, seq: int, current: np.ndarray, previous: np.ndarray | None, resolution_m: float,
               pose: Pose2D | None = None, goal: SharedGoal | None = None, team_channels: bool = False) -> MapUpdate:
    """The update from ``previous`` to ``current`` (``None``: the whole map); an empty window when equal.
    ``team_channels``: the last two channels of ``current`` are ``TEAM_CHANNEL_NAMES``."""
    if team_channels:
        names = channel_names(current.shape[0] - len(TEAM_CHANNEL_NAMES)) + TEAM_CHANNEL_NAMES
    else:
        names = channel_names(current.shape[0])
    update = MapUpdate.from_maps(agent_id, seq, current, previous, names, resolution_m, pose=pose)
    if update is None:
        rows, cols = current.shape[1:]
        update = MapUpdate(agent_id=agent_id, seq=seq, map_shape=(rows, cols), resolution_m=resolution_m,
                           channel_names=names, window=(0, 0, 0, 0), channels=current[:, :0, :0], pose=pose)
    if goal is not None:
        update.goal = goal
    return update


MAX_SHARED_GOAL_CELLS = 8192


def shared_goal(task: str, goal: ConfirmedGoal | None) -> SharedGoal | None:
    """A confirmed goal for the bus (at most ``MAX_SHARED_GOAL_CELLS`` of its cells, evenly subsampled)."""
    if goal is None:
        return None
    rows, cols = (np.asarray(v, dtype=np.int64) for v in goal.cells)
    step = max(1, math.ceil(len(rows) / MAX_SHARED_GOAL_CELLS))
    cells = [(int(r), int(c)) for r, c in zip(rows[::step], cols[::step], strict=True)]
    return SharedGoal(task=task, centroid_world=(float(goal.centroid_world[0]), float(goal.centroid_world[1])),
                      cells=cells, score=float(np.clip(goal.score, 0.0, 1.0)), n_detections=max(1, goal.n_detections))


def confirmed_goal(goal: SharedGoal, frame: MapFrame) -> ConfirmedGoal:
    cells = np.asarray(goal.cells, dtype=np.int64).reshape(-1, 2)
    r, c = frame.world_to_cell(*goal.centroid_world)
    return ConfirmedGoal(centroid_world=goal.centroid_world, centroid_cell=(int(r), int(c)),
                         cells=(cells[:, 0], cells[:, 1]), score=goal.score, n_detections=goal.n_detections)


def apply_update(maps: dict[int, np.ndarray], update: MapUpdate) -> np.ndarray:
    """Write ``update`` into the broker's copy of that agent's map (a fresh zero map when it has none, or
    when the shape changed) and return it."""
    shape = (len(update.channel_names), *update.map_shape)
    target = maps.get(update.agent_id)
    if target is None or target.shape != shape or update.full:
        target = np.zeros(shape, dtype=update.channels.dtype)
        maps[update.agent_id] = target
    update.apply_to(target)
    return target


def frontier_from_utility(row: FrontierUtility) -> Frontier:
    """A ``Frontier`` good enough for allocation (which only compares waypoints)."""
    r, c = int(row.waypoint[0]), int(row.waypoint[1])
    return Frontier(frontier_id=int(row.frontier_id), cells=np.array([[r, c]], dtype=np.int64), size=1,
                    centroid=(float(r), float(c)), waypoint=(r, c), distance_m=math.nan, priority=0.0)


def proposal_from_message(msg: FrontierUtilities) -> Proposal:
    frontiers = [frontier_from_utility(f) for f in msg.frontiers]
    return Proposal(msg.agent_id, frontiers, np.array([f.utility for f in msg.frontiers], dtype=np.float64))


def utilities_message(agent_id: int, seq: int, proposal: Proposal | None, frame: MapFrame,
                      pose: Pose2D | None, heading: Frontier | None = None) -> FrontierUtilities:
    """The agent's request for this step; ``proposal=None`` (or no frontier) says it needs none, and
    ``heading`` is then the frontier it keeps (held out of the others' allocation)."""
    rows = []
    if proposal is not None:
        for f, u in zip(proposal.frontiers, proposal.utilities, strict=True):
            x, y = frame.cell_to_world(*f.waypoint)
            waypoint = (int(f.waypoint[0]), int(f.waypoint[1]))
            rows.append(FrontierUtility(frontier_id=int(f.frontier_id), waypoint=waypoint,
                                        world_xy=(float(x), float(y)), utility=float(np.clip(u, -1e6, 1e6))))
    heading_to = None if heading is None else (int(heading.waypoint[0]), int(heading.waypoint[1]))
    return FrontierUtilities(agent_id=agent_id, seq=seq, pose=pose, frontiers=rows, heading_to=heading_to,
                             heading_frontier_id=None if heading is None else int(heading.frontier_id))


def _held(frontier_id: int | None, cell: tuple[int, int]) -> Frontier:
    r, c = int(cell[0]), int(cell[1])
    return Frontier(frontier_id=-1 if frontier_id is None else int(frontier_id),
                    cells=np.array([[r, c]], dtype=np.int64), size=1, centroid=(float(r), float(c)),
                    waypoint=(r, c), distance_m=math.nan, priority=0.0)


def held_frontiers(states: dict[int, AgentState], exclude: set[int]) -> list[Frontier]:
    """The frontiers other agents are heading to, from their latest states."""
    return [_held(states[aid].frontier_id, states[aid].waypoint) for aid in sorted(states)
            if aid not in exclude and states[aid].waypoint is not None]


def batch_held_frontiers(batch: dict[int, FrontierUtilities], states: dict[int, AgentState],
                         live: set[int]) -> list[Frontier]:
    """The frontiers held out of one step's allocation, as the in-process ``Team`` holds them: what every
    live agent that asks for none said in this step's request it keeps heading to; for a live agent whose
    request is missing (a straggler), its latest state."""
    held = [_held(m.heading_frontier_id, m.heading_to) for aid, m in sorted(batch.items())
            if aid in live and not m.frontiers and m.heading_to is not None]
    stragglers = {a: s for a, s in states.items() if a in live and a not in batch}
    return held + held_frontiers(stragglers, set())


def match_assignment(proposal: Proposal, assigned: AssignedFrontier,
                     same_frontier_cells: float = 10.0) -> tuple[Frontier, float] | None:
    """The frontier of ``proposal`` an assignment refers to (the broker may hand out the waypoint of a
    nearby duplicate proposed by another agent: the agent then heads for that waypoint); ``None`` when the
    assignment answers another request."""
    best, best_d, best_u = None, math.inf, 0.0
    for f, u in zip(proposal.frontiers, proposal.utilities, strict=True):
        d = math.hypot(f.waypoint[0] - assigned.waypoint[0], f.waypoint[1] - assigned.waypoint[1])
        if d < best_d:
            best, best_d, best_u = f, d, float(u)
    if best is None or best_d > same_frontier_cells:
        return None
    utility = best_u if assigned.utility is None else float(assigned.utility)
    if best_d == 0:
        return best, utility
    return dataclasses.replace(best, waypoint=(int(assigned.waypoint[0]), int(assigned.waypoint[1]))), utility


def waypoint_cell(frame: MapFrame, world_xy: tuple[float, float] | None) -> tuple[int, int] | None:
    if world_xy is None:
        return None
    r, c = frame.world_to_cell(world_xy[0], world_xy[1])
    return int(r), int(c)


# ---------------------------------------------------------------------- the team: claims, orders, memory
def team_claims(claims: AgentClaims) -> TeamClaims:
    return TeamClaims(lead=claims.lead, gave_up=[(float(x), float(y)) for x, y in claims.gave_up[-256:]],
                      exhausted=claims.exhausted)


def agent_claims(agent_id: int, pose: Pose2D | None, goal: SharedGoal | None, claims: TeamClaims | None,
                 frame: MapFrame) -> AgentClaims:
    """An agent's claims as the broker rebuilds them from its map update of the step."""
    claims = claims or TeamClaims()
    return AgentClaims(agent_id=agent_id, pose=pose, goal=None if goal is None else confirmed_goal(goal, frame),
                       lead=claims.lead, gave_up=tuple(tuple(p) for p in claims.gave_up), exhausted=claims.exhausted)


def orders_message(decision: TeamDecision, seq: int) -> TeamOrders:
    source = decision.goal_source
    return TeamOrders(seq=seq, adopt={aid: source for aid in decision.adopt if source is not None},
                      hold_approach=sorted(decision.hold_approach), hold_memory=sorted(decision.hold_memory),
                      teammates_exhausted=dict(decision.teammates_exhausted))


def agent_orders(msg: TeamOrders, goals: dict[int, SharedGoal], agent_id: int, frame: MapFrame) -> AgentOrders:
    """This agent's share of the team's decision (its goal to adopt comes from the fusion's ``goals``)."""
    source = msg.adopt.get(agent_id)
    shared = goals.get(source) if source is not None else None
    return AgentOrders(adopt=None if shared is None else confirmed_goal(shared, frame),
                       hold_approach=agent_id in msg.hold_approach, hold_memory=agent_id in msg.hold_memory,
                       teammates_exhausted=msg.teammates_exhausted.get(agent_id, True))


def memory_change(op: MemoryOp) -> MemoryChange:
    return MemoryChange(kind=op.kind, label=op.label, x=op.x, y=op.y, score=op.score, step=op.step,
                        colour=op.colour, entry_id=op.entry_id)


def memory_op(change: MemoryChange) -> MemoryOp:
    return MemoryOp(kind=change.kind, label=change.label, x=change.x, y=change.y, score=change.score,
                    step=change.step, colour=None if change.colour is None else tuple(change.colour),
                    entry_id=change.entry_id)


def memory_records(memory: ObjectMemory) -> list[MemoryRecord]:
    return [MemoryRecord(**e.to_dict()) for e in memory.entries]


def memory_entries(records: list[MemoryRecord]) -> list[MemoryEntry]:
    return [MemoryEntry(**{**r.model_dump(), "colour": None if r.colour is None else tuple(r.colour),
                           "seen_by": tuple(r.seen_by)}) for r in records]
