"""One robot's agent: the library policy (``policy.NavigationAgent``) on the bus, detector and reasoner
over HTTP -- one agent of the very team ``goalvlm eval`` measures, with the fusion broker doing the team's
half of each step.

Per observation (``agent/<id>/obs``):

1. ``perceive``; publish the map update (only the window that changed since the last update, the whole
   map first and whenever a fusion broker appears, so a restarted broker resynchronises) with the team
   channels (cells seen from up close, the trail), the agent's claims (pose, confirmed goal, memory lead,
   goals given up, out of frontiers) and what it changed in its replica of the team memory;
2. in lockstep (``fusion_sync``) wait for the broker's fused map of this very step: the fused map, the
   team memory and the team's decision (``team.decide``) -- what the in-process ``Team`` computes. When the
   broker is gone or late the agent goes on alone: the max of its own map and the last fused map, its own
   memory, no teammate's goal;
3. every step a frontier request (empty when none is needed); when one is needed wait for the broker's
   assignment, or -- broker gone or silent -- choose alone with the same ``allocate_team``, holding out the
   frontiers the other live agents last said they were heading to; then ``act`` and publish the state and
   the command.

The agent id comes from ``GOALVLM_RUNTIME_AGENT_ID`` or is claimed (the lowest free id among live agents),
so identical replicas need no per-replica configuration. A new episode id in the task starts a fresh
policy (a new house); a new subtask of the same episode keeps the maps and the memory. A ``standby`` task
(an operator withdrew the goal) makes the agent answer every frame with STOP -- hold still, so a drone's
gateway keeps hearing its planner -- without perceiving, until the next task.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np
from goalvlm.actions import Action
from goalvlm.agent import AgentObservation, NavigationAgent
from goalvlm.allocation import SAME_FRONTIER_CELLS, Proposal, allocate_team
from goalvlm.bus import (
    AliveChange,
    Node,
    key_all_agents,
    key_assignment,
    key_cmd,
    key_events,
    key_frontier_utilities,
    key_fused_map,
    key_map,
    key_obs,
    key_state,
    key_task,
)
from goalvlm.config import GoalVLMConfig
from goalvlm.geometry import MapFrame
from goalvlm.memory import MemoryOp
from goalvlm.messages import (
    MAX_MEMORY_CHANGES,
    MAX_MEMORY_ENTRIES,
    AgentState,
    Assignment,
    Command,
    DropReason,
    Event,
    FusedMap,
    Observation,
    Task,
)
from goalvlm.planning import IncrementalDilation, body_kernel
from goalvlm.runtime.exchange import (
    agent_orders,
    held_frontiers,
    map_update,
    match_assignment,
    memory_change,
    memory_entries,
    memory_records,
    shared_goal,
    split_team_channels,
    team_claims,
    utilities_message,
    waypoint_cell,
    with_team_channels,
)
from goalvlm.runtime.settings import RuntimeSettings
from goalvlm.sequence import SequenceGate
from goalvlm.team import AgentOrders, clear_bodies

from services.common.bus_service import (
    configure_logging,
    mark_ready,
    open_claiming_node,
    open_node,
    serve_diag,
    stop_on_signals,
)

log = logging.getLogger("goalvlm.agent")


class AgentService:
    def __init__(self, cfg: GoalVLMConfig, rt: RuntimeSettings, node: Node, agent_id: int,
                 detector: Any = None, reasoner: Any = None, memory_factory: Any = None):
        self.cfg, self.rt, self.node, self.agent_id = cfg, rt, node, agent_id
        self.detector, self.reasoner, self.memory_factory = detector, reasoner, memory_factory
        self.frame = MapFrame.from_config(cfg.mapping)
        self.res = self.frame.resolution_m
        self.body = body_kernel(cfg)
        self.bodies = IncrementalDilation(self.body)
        self.cond = threading.Condition()
        self.fused: FusedMap | None = None
        self.assignments: list[tuple[int, Assignment]] = []  # (arrival number, message), the latest few
        self.assignment_count = 0
        self.pending_task: Task | None = None
        self.others: dict[int, AgentState] = {}
        self.live_agents: set[int] = set()
        self.fusion_alive = False
        self.resync = True
        self.policy: NavigationAgent | None = None
        # where teammates have stood in this episode (the fusion's poses, step by step): the team trail while
        # the broker's fused trail is missing
        self.teammate_trail = np.zeros(self.frame.shape, bool)
        # what this agent changed in its memory replica and the team memory has not folded yet: (seq, op)
        self.unfolded: list[tuple[int, MemoryOp]] = []
        self.task: Task | None = None
        self.standby: Task | None = None  # the withdrawn subtask while standing by
        self.episode_first_seq = 0
        self.last_sent: np.ndarray | None = None
        self.last_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.last_seq = 0
        self.obs_seq = SequenceGate()
        self.degraded: set[str] = set()
        self.stats = {"steps": 0, "fusion_timeouts": 0, "broker_allocations": 0, "solo_allocations": 0,
                      "assignment_timeouts": 0, "map_bytes": 0, "last_map_bytes": 0, "adopted_goals": 0,
                      "team_orders": 0, "solo_orders": 0, "memory_syncs": 0,
                      "degraded_steps": {}}  # component -> steps it was degraded (detector, reasoner)
        self.obs_box = None

    # ------------------------------------------------------------------ wiring
    def start(self) -> None:
        n, m = self.node, self.node.mission
        self.obs_box = n.inbox(key_obs(m, self.agent_id), Observation, maxsize=8)
        n.subscribe(key_fused_map(m), FusedMap, self._on_fused)
        n.subscribe(key_assignment(m), Assignment, self._on_assignment)
        n.subscribe(key_task(m), Task, self._on_task)
        n.subscribe(key_all_agents(m, "state"), AgentState, self._on_state)
        n.watch_alive(self._on_fusion_alive, service="fusion")
        n.watch_alive(self._on_agent_alive, service="agent")
        serve_diag(n, "agent", self.agent_id, self.status)
        current = n.get_one(key_task(m), Task, timeout_s=1.0)  # joining a mission already under way
        if current is not None:
            self._on_task(current, key_task(m))

    def status(self) -> dict[str, Any]:
        with self.cond:
            task = None if self.task is None else {"episode_id": self.task.episode_id, "index": self.task.index}
            return {"agent_id": self.agent_id, "task": task, "fusion_alive": self.fusion_alive, **self.stats,
                    "degraded_steps": dict(self.stats["degraded_steps"])}

    def _on_fused(self, msg: FusedMap, key: str) -> None:
        if msg.channels.shape[1:] != self.frame.shape:
            self.node.drops.count(key, DropReason.INVALID, f"fused map {msg.channels.shape} for {self.frame.shape}")
            return
        with self.cond:
            self.fused = msg
            self.cond.notify_all()

    def _on_assignment(self, msg: Assignment, key: str) -> None:
        with self.cond:
            self.assignment_count += 1
            self.assignments.append((self.assignment_count, msg))
            del self.assignments[:-32]
            self.cond.notify_all()

    def _on_task(self, msg: Task, key: str) -> None:
        with self.cond:
            self.pending_task = msg
            self.cond.notify_all()

    def _on_state(self, msg: AgentState, key: str) -> None:
        if msg.agent_id != self.agent_id:
            with self.cond:
                self.others[msg.agent_id] = msg

    def _on_fusion_alive(self, change: AliveChange) -> None:
        with self.cond:
            if change.alive and not self.fusion_alive:
                self.resync = True  # a (re)started broker knows nothing: send the whole map next
            self.fusion_alive = change.alive
            self.cond.notify_all()

    def _on_agent_alive(self, change: AliveChange) -> None:
        if not change.node_id.isdigit():
            return
        aid = int(change.node_id)
        with self.cond:
            if change.alive:
                self.live_agents.add(aid)
            else:
                self.live_agents.discard(aid)
                self.others.pop(aid, None)

    # ------------------------------------------------------------------ task
    def _take_task(self) -> None:
        with self.cond:
            task, self.pending_task = self.pending_task, None
        if task is None:
            return
        if task.standby:
            if self.standby is None:
                log.info("standing by: subtask %d of %s withdrawn", task.index, task.episode_id)
            self.standby = task
            self._publish_state(self.last_seq)
            return
        if (self.standby is None and self.task is not None
                and (task.episode_id, task.index) == (self.task.episode_id, self.task.index)):
            return
        self.standby = None
        if self.policy is None or self.task is None or task.episode_id != self.task.episode_id:
            memory = self.memory_factory() if self.memory_factory is not None else None
            self.policy = NavigationAgent(self.cfg, self.agent_id, detector=self.detector, reasoner=self.reasoner,
                                          memory=None if memory is None else memory.replica(), frame=self.frame,
                                          seed=self.cfg.sim.seed)
            self.last_sent = None
            self.unfolded = []
            self.teammate_trail = np.zeros(self.frame.shape, bool)
            self.episode_first_seq = self.last_seq + 1 if self.stats["steps"] else 0
        self.policy.start_subtask(task.goal_text)
        self.task = task
        log.info("subtask %d of %s: %s", task.index, task.episode_id, task.goal_text)
        self._publish_state(self.last_seq)

    # ------------------------------------------------------------------ step
    def _wait_for_fusion(self, seq: int) -> None:
        deadline = time.monotonic() + self.rt.fusion_wait_s
        with self.cond:
            if self.rt.fusion_sync:
                while (self.fusion_alive and not self._fused_of(seq) and not self._withdrawn()
                       and time.monotonic() < deadline):
                    self.cond.wait(timeout=0.05)
                if self.fusion_alive and not self._fused_of(seq) and not self._withdrawn():
                    self.stats["fusion_timeouts"] += 1

    def _fused_of(self, seq: int) -> bool:
        f = self.fused
        return (f is not None and f.complete_seq is not None and f.complete_seq >= seq
                and f.contributor_seqs.get(self.agent_id, -1) >= seq
                and min(f.contributor_seqs.values()) >= self.episode_first_seq)

    def _team_view(self, seq: int, own: np.ndarray) -> tuple[np.ndarray, FusedMap | None]:
        """The fused map to plan on (own channels only), and this step's complete fusion if there is one.
        Without this step's fusion: the max of the own map and the last fused map of this house."""
        with self.cond:
            fused = self.fused
            current = self._fused_of(seq)
        if current:
            grid, _, _ = split_team_channels(fused.channels.astype(own.dtype, copy=False))
            return grid, fused
        if (fused is None or not fused.contributor_seqs or fused.channels.shape[0] != own.shape[0] + 2
                or min(fused.contributor_seqs.values()) < self.episode_first_seq):
            return own, None
        grid, _, _ = split_team_channels(fused.channels.astype(own.dtype, copy=False))
        return np.maximum(own, grid), None

    def _sync_memory(self, fused: FusedMap | None) -> None:
        """Take the team memory of this step's fusion, then replay what the team has not folded yet."""
        memory = self.policy.memory
        if fused is None or memory is None:
            return
        folded = fused.memory_seqs.get(self.agent_id)
        if folded is None:
            return
        self.unfolded = [(s, op) for s, op in self.unfolded if s > folded]
        memory.rebase(memory_entries(fused.memory), fused.memory_next_id, [op for _, op in self.unfolded])
        self.stats["memory_syncs"] += 1

    def _see_team(self, fused: FusedMap | None, view: np.ndarray) -> np.ndarray:
        """The team's trail, close looks and bodies (``Team`` computes them from its agents); returns the
        planning map with the cells agents' bodies covered cleared, as in process."""
        p = self.policy
        if fused is not None:
            _, close, trail = split_team_channels(fused.channels)
            for agent, (x, y, _) in fused.agent_poses.items():
                r, c = self.frame.world_to_cell(x, y)
                if agent != self.agent_id and self.frame.in_bounds(r, c):
                    self.teammate_trail[int(r), int(c)] = True
            team = len(fused.contributors) > 1
        else:
            close, trail = p.close_seen, p.trail | self.teammate_trail
            team = bool(self.teammate_trail.any())
        bodies = None
        if team:
            view, bodies = clear_bodies(view, trail, self.body, self.bodies)
        p.see_team(trail, close, bodies)
        return view

    def _follow_team(self, fused: FusedMap | None, seq: int) -> None:
        p = self.policy
        if fused is not None and fused.orders is not None and fused.orders.seq == seq:
            orders = agent_orders(fused.orders, fused.goals, self.agent_id, self.frame)
            self.stats["team_orders"] += 1
        else:
            orders = AgentOrders()  # alone: nobody's goal to adopt, nobody to hold back for
            self.stats["solo_orders"] += 1
        if orders.adopt is not None and p.confirmed_goal is None:
            self.stats["adopted_goals"] += 1
        p.follow(orders)

    def _await_assignment(self, proposal: Proposal, seq: int, mark: int):
        deadline = time.monotonic() + self.rt.assignment_wait_s
        with self.cond:
            while self.fusion_alive and not self._withdrawn() and time.monotonic() < deadline:
                for number, a in self.assignments:
                    # only the answer to this step's request (a late answer to an older one is not it)
                    answers = number > mark and (a.seq is None or a.seq == seq)
                    entry = a.for_agent(self.agent_id) if answers else None
                    if entry is not None:
                        pick = match_assignment(proposal, entry, SAME_FRONTIER_CELLS)
                        if pick is not None:
                            return pick
                mark = self.assignment_count
                self.cond.wait(timeout=0.05)
            if self.fusion_alive and not self._withdrawn():
                self.stats["assignment_timeouts"] += 1
        return None

    def _withdrawn(self) -> bool:
        """A standby task is waiting (under ``cond``): a teammate that took it first never sends this step's
        update or request, so the step ends on this agent's own map rather than waiting for the team."""
        return self.pending_task is not None and self.pending_task.standby

    def _choose_alone(self, proposal: Proposal):
        with self.cond:
            others = {a: s for a, s in self.others.items() if a in self.live_agents}
        held = held_frontiers(others, {self.agent_id})
        radius = self.cfg.coordination.neighbour_radius_m / self.res
        return allocate_team([proposal], held, "greedy", radius)[0]

    def _publish_map(self, seq: int, pose: tuple[float, float, float]) -> None:
        p = self.policy
        grid = with_team_channels(p.map.grid, p.close_seen, p.trail)
        with self.cond:
            full, self.resync = self.last_sent is None or self.resync, False
        ops = [] if p.memory is None else p.memory.take_ops()
        self.unfolded += [(seq, op) for op in ops]
        # a resync sends every change not folded yet: the broker that lost them is gone
        changes = self.unfolded if full else [(seq, op) for op in ops]
        update = map_update(self.agent_id, seq, grid, None if full else self.last_sent, self.res, pose,
                            goal=shared_goal(self._task_key(), p.confirmed_goal), team_channels=True)
        update.claims = team_claims(p.claims())
        update.memory_changes = [memory_change(op) for _, op in changes[-MAX_MEMORY_CHANGES:]]
        if full and p.memory is not None:
            update.memory = memory_records(p.memory)[:MAX_MEMORY_ENTRIES]
        self.last_sent = grid
        size = self.node.publish(key_map(self.node.mission, self.agent_id), update)
        self.stats["map_bytes"] += size
        self.stats["last_map_bytes"] = size

    def _task_key(self) -> str:
        return "" if self.task is None else f"{self.task.episode_id}/{self.task.index}"

    def step(self, obs: Observation) -> Command:
        p = self.policy
        seq = obs.seq
        self.last_seq, self.last_pose = seq, obs.pose
        p.perceive(AgentObservation(rgb=obs.rgb, depth=obs.depth, pose=obs.pose, intrinsics=obs.camera, step=seq,
                                    ground_truth=obs.to_ground_truth(), camera_height_m=obs.camera_height_m,
                                    elevation_rad=obs.elevation_rad, roll_rad=obs.roll_rad))
        self._publish_map(seq, obs.pose)
        self._wait_for_fusion(seq)
        view, fused = self._team_view(seq, p.map.grid)
        self._sync_memory(fused)
        view = self._see_team(fused, view)
        self._follow_team(fused, seq)
        need = p.needs_frontier()
        proposal = p.propose(view) if need else None
        with self.cond:
            mark = self.assignment_count
        self.node.publish(key_frontier_utilities(self.node.mission, self.agent_id),
                          utilities_message(self.agent_id, seq, proposal, self.frame, obs.pose,
                                            heading=None if need else p.target))
        if proposal is not None:
            if not proposal.frontiers:
                p.assign(None)
            else:
                pick = self._await_assignment(proposal, seq, mark) if self.fusion_alive else None
                if pick is None:
                    pick = self._choose_alone(proposal)
                    self.stats["solo_allocations"] += 1
                else:
                    self.stats["broker_allocations"] += 1
                p.assign(*pick)
        action = p.act(view)
        self.stats["steps"] += 1
        for component in p.state.degraded:
            self.stats["degraded_steps"][component] = self.stats["degraded_steps"].get(component, 0) + 1
        self._publish_state(seq)
        cmd = Command(agent_id=self.agent_id, seq=seq, action=action)
        self.node.publish(key_cmd(self.node.mission, self.agent_id), cmd)
        return cmd

    def _publish_state(self, seq: int) -> None:
        s = self.policy.state if self.policy is not None else None
        degraded = {k: True for k in (s.degraded if s else {})}
        degraded["fusion"] = not self.fusion_alive
        now_degraded = {k for k, v in degraded.items() if v}
        for kind, names in (("degraded", now_degraded - self.degraded), ("recovered", self.degraded - now_degraded)):
            for name in sorted(names):
                self.node.publish(key_events(self.node.mission), Event(
                    kind=kind, source=f"agent/{self.agent_id}", payload={"component": name, "seq": seq}))
        self.degraded = now_degraded
        if self.standby is not None:
            task, mode, why = self.standby, "standby", "standing by: the operator withdrew the goal"
        else:
            task, mode = self.task, str(s.mode) if s else "idle"
            why = s.why if s else "no task"
        msg = AgentState(
            agent_id=self.agent_id, seq=seq, pose=self.last_pose, mode=mode,
            goal_text=task.goal_text if task else None,
            episode_id=task.episode_id if task else None,
            subtask_index=task.index if task else None,
            frontier_id=s.frontier_id if s else None,
            waypoint=waypoint_cell(self.frame, s.frontier_world) if s else None,
            degraded=degraded, why=why,
            goal_source=s.goal_source if s and s.goal_world is not None else None,
            goal_world=s.goal_world if s else None,
            lead=self.policy.lead.entry_id if self.policy is not None and self.policy.lead is not None else None)
        self.node.publish(key_state(self.node.mission, self.agent_id), msg)

    # ------------------------------------------------------------------ loop
    def _refusal(self, obs: Observation) -> str | None:
        """Why a schema-valid observation cannot be this agent's frame, if it cannot."""
        if obs.agent_id != self.agent_id:
            return f"observation of agent {obs.agent_id} on agent {self.agent_id}'s key"
        cam = self.cfg.camera
        if obs.depth.shape != (cam.processed_height, cam.processed_width):
            return (f"frame {obs.depth.shape[1]}x{obs.depth.shape[0]} is not the station's "
                    f"{cam.processed_width}x{cam.processed_height}")
        x, y, _ = obs.pose
        if not (self.frame.in_bounds(*(int(v) for v in self.frame.world_to_cell(x, y)))):
            return f"pose ({x:.1f}, {y:.1f}) m lies outside the map"
        return None

    def _hold(self, obs: Observation) -> None:
        self.last_seq, self.last_pose = obs.seq, obs.pose
        self._publish_state(obs.seq)
        self.node.publish(key_cmd(self.node.mission, self.agent_id),
                          Command(agent_id=self.agent_id, seq=obs.seq, action=Action.STOP))

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            self._take_task()
            item = self.obs_box.get_with_key(0.1)
            if item is None:
                continue
            self._take_task()
            key, obs = item
            refusal = self._refusal(obs)
            if refusal is None:
                # last: only a frame that is otherwise this agent's moves its sequence on
                refusal = self.obs_seq.check(obs.seq)
            if refusal is not None:
                self.node.drops.count(key, DropReason.INVALID, refusal)
                log.warning("dropped observation %d: %s", obs.seq, refusal)
                continue
            if self.standby is not None:
                self._hold(obs)
                continue
            if self.policy is None:
                log.warning("observation %d before any task: not answered", obs.seq)
                continue
            try:
                self.step(obs)
            except Exception:  # one bad step must not take the robot off the bus; the sim times it out
                log.exception("step %d failed", obs.seq)


def make_clients(cfg: GoalVLMConfig, rt: RuntimeSettings) -> tuple[Any, Any]:
    from goalvlm.clients import DetectorClient, ReasonerClient
    from goalvlm.config import model_token

    detector = DetectorClient(cfg.detector.url, timeout_s=cfg.detector.timeout_s,
                              image_format=rt.detector_image_format, token=model_token(cfg.detector))
    reasoner = None
    if cfg.policy.name == "goalvlm" and cfg.policy.use_reasoning:
        reasoner = ReasonerClient(cfg.reasoner.url, timeout_s=cfg.reasoner.timeout_s,
                                  token=model_token(cfg.reasoner))
    return detector, reasoner


def memory_factory(cfg: GoalVLMConfig):
    if not cfg.policy.use_memory:
        return None
    from goalvlm.memory import ObjectMemory
    from goalvlm.text import get_text_encoder

    encoder = get_text_encoder()
    return lambda: ObjectMemory(encoder, match_threshold=cfg.policy.memory_match_threshold,
                                relation_radius_m=cfg.policy.memory_relation_radius_m)


def run(cfg: GoalVLMConfig, host: str | None = None, port: int | None = None, log_level: str = "info") -> int:
    configure_logging(log_level, "agent")
    rt = RuntimeSettings()
    stop = stop_on_signals()
    if rt.agent_id is None and cfg.bus.tls_identities is not None:
        node, agent_id = open_claiming_node(cfg, "agent")  # holds its id already
    else:
        node = open_node(cfg, "agent", "unclaimed" if rt.agent_id is None else rt.agent_id)
    try:
        if rt.agent_id is None:
            if cfg.bus.tls_identities is None:
                agent_id = node.claim_lowest_free_id("agent")
        else:
            agent_id = rt.agent_id
            node.declare_alive("agent", agent_id)
        node.node_id = str(agent_id)
        detector, reasoner = make_clients(cfg, rt)
        service = AgentService(cfg, rt, node, agent_id, detector, reasoner, memory_factory(cfg))
        service.start()
        mark_ready(rt)
        log.info("agent %d up (mission %s)", agent_id, node.mission)
        service.run(stop)
    finally:
        node.close()
    return 0
