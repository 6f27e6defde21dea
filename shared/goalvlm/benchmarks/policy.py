"""The whole agent on the in-process fast path: one policy step, and the evaluator's loop throughput."""

from __future__ import annotations

import time

import numpy as np

from goalvlm.benchmarks import prefixed


def _setup(num_agents: int):
    from goalvlm.evaluation.runner import _agent_observation, build_team, build_world, config_for
    from goalvlm.sim.episodes import generate_episode

    options = {"split": "val", "agents": num_agents, "policy": "goalvlm"}
    cfg = config_for(options)
    episode = generate_episode("val", 0, num_agents=num_agents)
    world = build_world(cfg, episode)
    team = build_team(cfg, num_agents, episode.seed)
    team.start_subtask(episode.tasks[0].goal_text)
    return world, team, _agent_observation


def bench_agent_step() -> dict[str, float]:
    """One agent's whole policy step (map update, detection, GoalProjector, value map, frontier scoring when
    due, FMM planning, controller) on the 480 x 480 map; the simulator's render is excluded."""
    world, team, to_obs = _setup(1)
    samples = []
    for step in range(160):
        obs = to_obs(world.observe(0))
        t0 = time.perf_counter()
        actions = team.step([obs])
        dt = (time.perf_counter() - t0) * 1e3
        if step >= 10:
            samples.append(dt)
        world.step(dict(enumerate(actions)))
    arr = np.asarray(samples)
    return prefixed("agent_step", {"median_ms": float(np.median(arr)), "p90_ms": float(np.percentile(arr, 90))})


def bench_eval_loop() -> dict[str, float]:
    """Agent steps per second of the evaluator's loop with two agents: render, detect, reason, map, plan."""
    world, team, to_obs = _setup(2)
    for _ in range(10):
        actions = team.step([to_obs(world.observe(i)) for i in range(2)])
        world.step(dict(enumerate(actions)))
    n = 120
    t0 = time.perf_counter()
    for _ in range(n):
        actions = team.step([to_obs(world.observe(i)) for i in range(2)])
        world.step(dict(enumerate(actions)))
    return {"eval_agent_steps_per_s": round(2 * n / (time.perf_counter() - t0), 2)}


BENCHMARKS = {"agent_step": bench_agent_step, "eval_agent_steps_per_s": bench_eval_loop}
