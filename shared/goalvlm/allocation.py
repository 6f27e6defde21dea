"""Frontier allocation for a team: which agent heads for which frontier.

Every agent that needs a new frontier proposes its candidates with a utility each (``Proposal``); the
team allocates them in one pass (``allocate_team``), holding out the frontiers other agents are already
heading to. The in-process ``Team`` and the fusion broker call the same function, so a distributed team
splits frontiers exactly as the evaluated one does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from goalvlm.coordination import allocate
from goalvlm.frontiers import Frontier

# two waypoints this close (cells) are one frontier: agents extract frontiers on slightly different maps,
# and a frontier's waypoint moves by a few cells as its unknown side is mapped
SAME_FRONTIER_CELLS = 10.0


@dataclass
class Proposal:
    """An agent's frontier candidates and their utilities for allocation."""

    agent_id: int
    frontiers: list[Frontier]
    utilities: np.ndarray  # (len(frontiers),) in [0, 1]
    reason_backend: str = ""


def same_frontier(a: Frontier, b: Frontier, radius_cells: float = SAME_FRONTIER_CELLS) -> bool:
    """Whether two frontiers' waypoints lie within ``radius_cells`` of each other."""
    return math.hypot(a.waypoint[0] - b.waypoint[0], a.waypoint[1] - b.waypoint[1]) <= radius_cells


def allocate_team(
    proposals: list[Proposal],
    held: list[Frontier],
    allocation: str = "greedy",
    neighbour_radius_cells: float = 30.0,
    same_frontier_cells: float = SAME_FRONTIER_CELLS,
) -> list[tuple[Frontier | None, float]]:
    """Frontier allocation for the agents that asked for one (in agent order), given the frontiers other
    agents already hold.

    The candidate set is the union of the proposals, de-duplicated by waypoint proximity; frontiers near a
    held one are taken. Utilities of an agent for candidates it did not propose are -1 (usable only as a
    spare). ``allocation`` is ``greedy`` (the paper's sequential greedy), ``optimal`` (Hungarian) or
    ``none`` (each agent takes its own best). An agent left without a pick takes its own best proposal.
    """
    union: list[Frontier] = []
    for p in proposals:
        for f in p.frontiers:
            if not any(same_frontier(f, g, same_frontier_cells) for g in union):
                union.append(f)
    free = [f for f in union if not any(same_frontier(f, h, neighbour_radius_cells) for h in held)] or union
    if not free:
        return [(None, 0.0) for _ in proposals]
    util = np.full((len(proposals), len(free)), -1.0)
    for i, p in enumerate(proposals):
        for f, u in zip(p.frontiers, p.utilities, strict=True):
            for j, g in enumerate(free):
                if same_frontier(f, g, same_frontier_cells):
                    util[i, j] = max(util[i, j], float(u))
    cells = np.array([f.waypoint for f in free], dtype=np.float64)
    method = allocation if len(proposals) > 1 else "none"
    picks = allocate(method, util, cells, neighbour_radius_cells)
    out: list[tuple[Frontier | None, float]] = []
    for p, j, row in zip(proposals, picks, util, strict=True):
        if j is None or j < 0 or row[j] < 0:
            if p.frontiers:
                k = int(np.argmax(p.utilities))
                out.append((p.frontiers[k], float(p.utilities[k])))
            else:
                out.append((None, 0.0))
        else:
            out.append((free[j], float(row[j])))
    return out
