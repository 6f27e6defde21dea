"""The map-fusion broker: max-fuses the agents' maps, publishes the fused map and allocates frontiers.

* Map updates (``agent/*/map``) are applied to a copy of every agent's map; the fused map is their
  element-wise maximum (``coordination.fuse_maps``) plus what agents that left had mapped. It is published
  at ``fusion_rate_hz`` when it changed and, in lockstep, as soon as every live agent's update of a step
  is in (a "round"); ``map/fused`` is also a queryable snapshot.
* Frontier requests (``frontiers/utility/*``, one per agent per step; an empty one means "none needed")
  are batched per step: when every live agent has reported the step (or ``allocation_window_s`` passed)
  the agents that asked are allocated with ``policy.allocate_team`` -- the in-process Team's code --
  holding out the frontiers the other agents are heading to (from their states).
* An agent whose liveliness token disappears is forgotten: no pose, no held frontier, no pending
  request; its mapped cells stay in the fused map (what it saw is still true).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np
from goalvlm.allocation import allocate_team
from goalvlm.bus import (
    AliveChange,
    Node,
    key_all_agents,
    key_all_frontier_utilities,
    key_assignment,
    key_fused_map,
    key_task,
)
from goalvlm.config import GoalVLMConfig
from goalvlm.coordination import fuse_maps
from goalvlm.messages import (
    AgentState,
    AssignedFrontier,
    Assignment,
    FrontierUtilities,
    FusedMap,
    MapUpdate,
    SharedGoal,
    Task,
)
from goalvlm.runtime.exchange import apply_update, batch_held_frontiers, channel_names, proposal_from_message
from goalvlm.runtime.settings import RuntimeSettings

from services.common.bus_service import (
    configure_logging,
    mark_ready,
    open_node,
    serve_diag,
    stop_on_signals,
)

log = logging.getLogger("goalvlm.fusion")


def compact(channels: np.ndarray) -> np.ndarray:
    """Binary float maps travel as uint8 (4x smaller to compress and send, lossless)."""
    as_u8 = channels.astype(np.uint8)
    return as_u8 if np.array_equal(as_u8, channels) else channels


class FusionBroker:
    def __init__(self, cfg: GoalVLMConfig, rt: RuntimeSettings, node: Node):
        self.cfg, self.rt, self.node = cfg, rt, node
        self.res = cfg.mapping.resolution_m
        self.cond = threading.Condition()
        self.maps: dict[int, np.ndarray] = {}
        self.seqs: dict[int, int] = {}
        self.goals: dict[int, SharedGoal] = {}  # agent -> the goal its latest update says it has confirmed
        self.poses: dict[int, tuple[float, float, float]] = {}
        self.states: dict[int, AgentState] = {}
        self.retired: np.ndarray | None = None
        self.live: set[int] = set()
        self.requests: dict[int, dict[int, FrontierUtilities]] = {}
        self.request_t0: dict[int, float] = {}
        self.episode_id: str | None = None
        self.dirty = False
        self.last_round = -1
        self.version = 0
        self.assignment_version = 0
        self.latest: FusedMap | None = None
        self.published = 0
        self.allocations = 0
        self.partial_allocations = 0  # batches allocated before every live agent's request came

    # ------------------------------------------------------------------ wiring
    def start(self) -> None:
        n = self.node
        n.subscribe(key_all_agents(n.mission, "map"), MapUpdate, self._on_map)
        n.subscribe(key_all_agents(n.mission, "state"), AgentState, self._on_state)
        n.subscribe(key_all_frontier_utilities(n.mission), FrontierUtilities, self._on_utilities)
        n.subscribe(key_task(n.mission), Task, self._on_task)
        n.watch_alive(self._on_alive, service="agent")
        n.serve(key_fused_map(n.mission), lambda _p: self.snapshot())
        serve_diag(n, "fusion", 0, self.status)
        n.declare_alive("fusion", 0)

    def status(self) -> dict[str, Any]:
        with self.cond:
            return {"live_agents": sorted(self.live), "contributors": sorted(self.maps), "version": self.version,
                    "published": self.published, "allocations": self.allocations,
                    "partial_allocations": self.partial_allocations,
                    "seqs": {str(k): v for k, v in self.seqs.items()}}

    # ------------------------------------------------------------------ callbacks (short: store and notify)
    def _on_map(self, msg: MapUpdate, key: str) -> None:
        with self.cond:
            apply_update(self.maps, msg)
            self.seqs[msg.agent_id] = msg.seq
            if msg.goal is None:
                self.goals.pop(msg.agent_id, None)
            else:
                self.goals[msg.agent_id] = msg.goal
            if msg.pose is not None:
                self.poses[msg.agent_id] = msg.pose
            self.dirty = True
            self.cond.notify_all()

    def _on_state(self, msg: AgentState, key: str) -> None:
        with self.cond:
            self.states[msg.agent_id] = msg

    def _on_utilities(self, msg: FrontierUtilities, key: str) -> None:
        with self.cond:
            self.requests.setdefault(msg.seq, {})[msg.agent_id] = msg
            self.request_t0.setdefault(msg.seq, time.monotonic())
            self.cond.notify_all()

    def _on_task(self, msg: Task, key: str) -> None:
        with self.cond:
            if msg.episode_id != self.episode_id:
                # a new house: what departed agents mapped belongs to the old one; live agents start their
                # new maps with a full update, which replaces their copies here
                self.episode_id = msg.episode_id
                self.retired = None
                self.states.clear()
                self.requests.clear()
                self.request_t0.clear()
                self.dirty = True

    def _on_alive(self, change: AliveChange) -> None:
        if not change.node_id.isdigit():
            return
        aid = int(change.node_id)
        with self.cond:
            if change.alive:
                self.live.add(aid)
            else:
                self.live.discard(aid)
                self._forget(aid)
            self.cond.notify_all()

    def _forget(self, aid: int) -> None:
        grid = self.maps.pop(aid, None)
        if grid is not None:
            self.retired = grid.copy() if self.retired is None or self.retired.shape != grid.shape else (
                np.maximum(self.retired, grid))
        self.seqs.pop(aid, None)
        self.goals.pop(aid, None)
        self.poses.pop(aid, None)
        self.states.pop(aid, None)
        for batch in self.requests.values():
            batch.pop(aid, None)
        self.dirty = True
        log.info("agent %d left: forgotten", aid)

    # ------------------------------------------------------------------ fusion
    def _contributors(self) -> list[int]:
        return sorted(a for a in self.maps if a in self.live)

    def _build(self) -> FusedMap | None:
        contributors = self._contributors()
        grids = [self.maps[a] for a in contributors]
        if self.retired is not None and (not grids or self.retired.shape == grids[0].shape):
            grids.append(self.retired)
        if not grids:
            return None
        fused = fuse_maps(grids) if len(grids) > 1 else grids[0]
        seqs = {a: self.seqs[a] for a in contributors if a in self.seqs}
        complete = bool(seqs) and all(a in seqs for a in self.live)
        self.version += 1
        return FusedMap(version=self.version, resolution_m=self.res, channel_names=channel_names(fused.shape[0]),
                        channels=compact(fused), contributors=contributors,
                        agent_poses={a: self.poses[a] for a in contributors if a in self.poses},
                        contributor_seqs=seqs, complete_seq=min(seqs.values()) if complete else None,
                        goals={a: self.goals[a] for a in contributors if a in self.goals})

    def snapshot(self) -> FusedMap | None:
        with self.cond:
            if self.dirty or self.latest is None:
                built = self._build()
                if built is not None:
                    self.latest = built
                    self.dirty = False
            return self.latest

    def _round_ready(self) -> bool:
        """Every live agent's latest update is of the same, new step."""
        contributors = self._contributors()
        if not contributors:
            return False
        live_seqs = {self.seqs[a] for a in contributors}
        if len(live_seqs) != 1 or any(a not in self.seqs for a in self.live):
            return False
        return next(iter(live_seqs)) > self.last_round

    def _publish(self) -> None:
        msg = self._build()
        self.dirty = False
        if msg is None:
            return
        self.latest = msg
        if msg.contributor_seqs:
            self.last_round = max(self.last_round, min(msg.contributor_seqs.values()))
        self.published += 1
        self.node.publish(key_fused_map(self.node.mission), msg)

    # ------------------------------------------------------------------ allocation
    def _due_batches(self, now: float) -> list[int]:
        due = []
        for seq in sorted(self.requests):
            batch = self.requests[seq]
            complete = self.live <= set(batch)
            if complete or now - self.request_t0.get(seq, now) >= self.rt.allocation_window_s:
                due.append(seq)
        return due

    def _allocate(self, seq: int) -> None:
        batch = self.requests.pop(seq, {})
        self.request_t0.pop(seq, None)
        asking = [batch[a] for a in sorted(batch) if batch[a].frontiers and a in self.live]
        if not asking:
            return
        proposals = [proposal_from_message(m) for m in asking]
        held = batch_held_frontiers(batch, self.states, self.live)
        partial = not self.live <= set(batch)
        radius = self.cfg.coordination.neighbour_radius_m / self.res
        picks = allocate_team(proposals, held, self.cfg.coordination.allocation, radius)
        rows = []
        for msg, (frontier, utility) in zip(asking, picks, strict=True):
            if frontier is None:
                continue
            world = next((f.world_xy for m in asking for f in m.frontiers
                          if tuple(f.waypoint) == tuple(frontier.waypoint)), None)
            rows.append(AssignedFrontier(agent_id=msg.agent_id, frontier_id=frontier.frontier_id,
                                         waypoint=frontier.waypoint, world_xy=world, utility=float(utility)))
        self.assignment_version += 1
        self.allocations += 1
        self.partial_allocations += partial
        self.node.publish(key_assignment(self.node.mission), Assignment(
            version=self.assignment_version, seq=seq, partial=partial, assignments=rows))

    # ------------------------------------------------------------------ loop
    def run(self, stop: threading.Event) -> None:
        period = 1.0 / self.rt.fusion_rate_hz
        next_tick = time.monotonic() + period
        while not stop.is_set():
            with self.cond:
                now = time.monotonic()
                if not (self._round_ready() or self._due_batches(now)):
                    self.cond.wait(timeout=max(0.0, min(next_tick - now, 0.05)))
                now = time.monotonic()
                if self._round_ready():
                    self._publish()
                elif now >= next_tick:
                    if self.dirty:
                        self._publish()
                    next_tick = now + period
                for seq in self._due_batches(now):
                    self._allocate(seq)


def run(cfg: GoalVLMConfig, host: str | None = None, port: int | None = None, log_level: str = "info") -> int:
    configure_logging(log_level, "fusion")
    rt = RuntimeSettings()
    stop = stop_on_signals()
    node = open_node(cfg, "fusion", 0)
    try:
        broker = FusionBroker(cfg, rt, node)
        broker.start()
        mark_ready(rt)
        log.info("fusion broker up (mission %s)", node.mission)
        broker.run(stop)
    finally:
        node.close()
    return 0
