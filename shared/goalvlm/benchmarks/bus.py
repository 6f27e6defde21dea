"""The bus cost of one lockstep step, without the policy's compute: ``bus_step_ms`` (observation published
-> command received, one agent, through a real fusion broker round), ``fused_map_latency_ms`` (map update
published -> the fused map of that step received) and ``bytes_per_agent_step`` (every message of one agent
for one step; the map update alone after the first step: floor 50 kB). Three Zenoh peers on 127.0.0.1 in
one process (sim, agent, fusion); the frames and map updates are real ones, rendered and mapped first."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from goalvlm.actions import Action
from goalvlm.bus import (
    Node,
    free_tcp_endpoint,
    key_cmd,
    key_frontier_utilities,
    key_fused_map,
    key_map,
    key_obs,
    key_state,
)
from goalvlm.config import GoalVLMConfig
from goalvlm.messages import AgentState, Command, FrontierUtilities, FusedMap, Observation, encode

STEPS = 40


def _recorded_steps(cfg: GoalVLMConfig) -> tuple[list[Observation], list]:
    """Observations and the map updates an agent sends for them: its map's channels (``agent_map_config``)
    and the team channels, the cells seen from close by and the trail."""
    from goalvlm.agent.agent import agent_map_config
    from goalvlm.mapping import EXPLORED, SemanticMap
    from goalvlm.runtime.exchange import map_update, with_team_channels
    from goalvlm.serve import import_services_module
    from goalvlm.sim.scene import make_box_room_scene
    from goalvlm.sim.world import World

    observation_message = import_services_module("services.sim.app").observation_message
    world = World(make_box_room_scene(6.0, 5.0), cfg, num_agents=1, seed=0)
    smap = SemanticMap(agent_map_config(cfg))
    close_seen = np.zeros(smap.frame.shape, bool)
    trail = np.zeros(smap.frame.shape, bool)
    rows, cols = np.indices(smap.frame.shape)
    cx, cy = smap.frame.cell_to_world(rows, cols)
    pattern = [Action.FORWARD, Action.FORWARD, Action.TURN_LEFT, Action.FORWARD, Action.TURN_RIGHT]
    observations, updates, previous = [], [], None
    for seq in range(STEPS):
        o = world.observe(0)
        observations.append(observation_message(o, seq))
        smap.update(o.depth, o.pose, o.intrinsics, camera_height_m=o.camera_height_m)
        smap.mark_visited(o.pose)
        trail[smap.frame.pose_to_cell(o.pose)] = True
        near = np.hypot(cx - o.pose[0], cy - o.pose[1]) <= cfg.policy.close_range_m
        close_seen |= (smap.grid[EXPLORED] > 0.5) & near
        grid = with_team_channels(smap.grid, close_seen, trail)
        updates.append(map_update(0, seq, grid, previous, smap.frame.resolution_m, o.pose, team_channels=True))
        previous = grid
        world.step({0: pattern[seq % len(pattern)]})
    return observations, updates


def bench_bus_step() -> dict[str, float]:
    from goalvlm.runtime.settings import RuntimeSettings
    from goalvlm.serve import import_services_module

    cfg = GoalVLMConfig()
    observations, updates = _recorded_steps(cfg)
    mission = f"bench{time.monotonic_ns()}"
    endpoint = free_tcp_endpoint()
    sim = Node.open(mission, "sim", 0, listen=[endpoint])
    agent = Node.open(mission, "agent", 0, connect=[endpoint])
    fusion_node = Node.open(mission, "fusion", 0, connect=[endpoint])
    stop = threading.Event()
    broker_cls = import_services_module("services.fusion.app").FusionBroker
    broker = broker_cls(cfg, RuntimeSettings(), fusion_node)
    broker.start()
    broker_thread = threading.Thread(target=broker.run, args=(stop,), daemon=True)
    broker_thread.start()
    agent.declare_alive("agent", 0)

    cond = threading.Condition()
    fused: dict[str, FusedMap | None] = {"latest": None}

    def on_fused(msg: FusedMap, key: str) -> None:
        with cond:
            fused["latest"] = msg
            cond.notify_all()

    agent.subscribe(key_fused_map(mission), FusedMap, on_fused)
    obs_box = agent.inbox(key_obs(mission, 0), Observation)
    cmd_box = sim.inbox(key_cmd(mission, 0), Command)
    fused_ms: list[float] = []
    sizes: list[dict[str, int]] = []

    def agent_loop() -> None:
        while not stop.is_set():
            obs = obs_box.get(0.1)
            if obs is None:
                continue
            seq = obs.seq % STEPS
            t0 = time.perf_counter()
            size = {"obs": len(encode(obs)), "map": agent.publish(key_map(mission, 0), updates[seq].model_copy(
                update={"seq": obs.seq}))}
            with cond:
                while not stop.is_set():
                    f = fused["latest"]
                    if f is not None and f.contributor_seqs.get(0, -1) >= obs.seq:
                        break
                    cond.wait(0.01)
            fused_ms.append((time.perf_counter() - t0) * 1e3)
            size["utilities"] = agent.publish(key_frontier_utilities(mission, 0),
                                              FrontierUtilities(agent_id=0, seq=obs.seq, pose=obs.pose))
            size["state"] = agent.publish(key_state(mission, 0), AgentState(
                agent_id=0, seq=obs.seq, pose=obs.pose, mode="explore", episode_id="bench", subtask_index=0,
                waypoint=(240, 250), frontier_id=1, degraded={"fusion": False}, why="explore frontier 1"))
            size["cmd"] = agent.publish(key_cmd(mission, 0), Command(agent_id=0, seq=obs.seq, action=Action.FORWARD))
            sizes.append(size)

    worker = threading.Thread(target=agent_loop, daemon=True)
    worker.start()
    try:
        _wait(lambda: broker.live == {0}, 5.0)
        sim.wait_for_subscribers(key_obs(mission, 0), 5.0)
        steps_ms = []
        for k in range(2 * STEPS + 5):
            obs = observations[k % STEPS].model_copy(update={"seq": k})
            t0 = time.perf_counter()
            sim.publish(key_obs(mission, 0), obs)
            cmd = cmd_box.get(5.0)
            if cmd is None:
                raise RuntimeError(f"no command for step {k}")
            steps_ms.append((time.perf_counter() - t0) * 1e3)
    finally:
        stop.set()
        worker.join(2.0)
        broker_thread.join(2.0)
        for node in (agent, fusion_node, sim):
            node.close()
    warm = np.asarray(steps_ms[5:])
    map_after_first = np.asarray([s["map"] for s in sizes[1:STEPS]])
    total = np.asarray([sum(s.values()) for s in sizes[1:STEPS]])
    return {
        "bus_step_ms_median": round(float(np.median(warm)), 3),
        "bus_step_ms_p99": round(float(np.percentile(warm, 99)), 3),
        "fused_map_latency_ms_median": round(float(np.median(fused_ms[5:])), 3),
        "fused_map_latency_ms_p99": round(float(np.percentile(fused_ms[5:], 99)), 3),
        "bytes_per_agent_step_median": float(np.median(total)),
        "bytes_per_agent_step_map_median": float(np.median(map_after_first)),
        "bytes_per_agent_step_map_max": float(map_after_first.max()),
        "bytes_per_agent_step_map_first": float(sizes[0]["map"]),
        "bytes_per_agent_step_observation_median": float(np.median([s["obs"] for s in sizes])),
    }


def _wait(cond: Callable[[], bool], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.01)


BENCHMARKS = {"bus_step": bench_bus_step}
