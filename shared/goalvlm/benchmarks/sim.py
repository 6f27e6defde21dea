"""Embedded world: frames per second of the Embree renderer (targets: 160 x 120 >= 150, 360 x 640 >= 15
on one core; ``render_*_fps`` from the process's CPU time, ``render_*_wall_fps`` from the wall clock),
world step and episode generation times.

Renders a generated house (``goalvlm.sim.house``) from poses spread over its navigable area, with one
other agent in the world; falls back to the box-room test scene if the house generator is unavailable
(reported as ``render_scene_is_house = 0``).
"""

from __future__ import annotations

import math
import time

import numpy as np

from goalvlm.actions import Action
from goalvlm.benchmarks import prefixed, time_ms
from goalvlm.config import CameraConfig, GoalVLMConfig
from goalvlm.geometry import CameraIntrinsics
from goalvlm.sim.navigation import NavigationGrid
from goalvlm.sim.render import OtherAgent, Renderer
from goalvlm.sim.world import World

BENCH_HOUSE_SEED = 10_000  # the first validation house


def _scene():
    try:
        from goalvlm.sim.house import generate_house
    except ImportError:
        from goalvlm.sim.scene import make_box_room_scene

        return make_box_room_scene(), False
    return generate_house(BENCH_HOUSE_SEED), True


def _poses(nav: NavigationGrid, n: int, seed: int = 0) -> list[tuple[float, float, float]]:
    rng = np.random.default_rng(seed)
    comp = nav.largest_component()
    return [(*nav.random_navigable_point(rng, comp), float(rng.uniform(-math.pi, math.pi))) for _ in range(n)]


def _fps(renderer: Renderer, poses, other: OtherAgent, repeats: int) -> tuple[float, float]:
    """Frames per second of one core, ``(from CPU time, from wall time)``.

    The floors are per core. ``goalvlm bench`` pins the process to one core, but on a shared machine the
    wall clock also counts the time other processes held that core; the CPU time this process spent is
    what one core actually needs per frame, so it is the primary figure and the wall-clock one is reported
    beside it."""
    for p in poses[:3]:
        renderer.render(p, 1.31, other_agents=[other])
    w0, c0 = time.perf_counter(), time.process_time()
    for k in range(repeats):
        renderer.render(poses[k % len(poses)], 1.31, other_agents=[other])
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return repeats / max(cpu, 1e-9), repeats / wall


def bench_render() -> dict[str, float]:
    scene, is_house = _scene()
    nav = NavigationGrid(scene)
    poses = _poses(nav, 40)
    other = OtherAgent(poses[0][0] + 0.6, poses[0][1], 0.17, 1.41, 1)
    cam = CameraConfig()
    small = CameraIntrinsics.from_config(cam)
    full = CameraIntrinsics.from_sensor(cam.sensor_width, cam.sensor_height, cam.sensor_width, cam.sensor_height,
                                        cam.hfov_deg)
    small_cpu, small_wall = _fps(Renderer(scene, small), poses, other, 200)
    full_cpu, full_wall = _fps(Renderer(scene, full), poses, other, 30)
    return {
        "render_160x120_fps": round(small_cpu, 1),
        "render_360x640_fps": round(full_cpu, 2),
        "render_160x120_wall_fps": round(small_wall, 1),
        "render_360x640_wall_fps": round(full_wall, 2),
        "render_scene_faces": float(len(scene.mesh.faces)),
        "render_scene_is_house": float(is_house),
    }


def bench_world() -> dict[str, float]:
    scene, _ = _scene()
    t0 = time.perf_counter()
    nav = NavigationGrid(scene)
    nav_ms = (time.perf_counter() - t0) * 1e3
    world = World(scene, GoalVLMConfig(), num_agents=2, seed=0, navigation=nav)
    actions = [Action.FORWARD, Action.TURN_LEFT, Action.FORWARD, Action.TURN_RIGHT_S]
    k = [0]

    def one_step():
        a = actions[k[0] % len(actions)]
        k[0] += 1
        world.step({0: a, 1: a})
        world.observe(0)
        world.observe(1)

    out = {"sim_navgrid_build_ms": round(nav_ms, 2)}
    out.update(prefixed("sim_step_2agents_observe", time_ms(one_step, repeats=30, warmup=3)))
    return out


def bench_episode() -> dict[str, float]:
    try:
        from goalvlm.sim.episodes import generate_episode
        from goalvlm.sim.house import generate_house  # noqa: F401
    except ImportError:
        return {}
    index = [0]

    def one():
        generate_episode("val", index[0], num_agents=2)
        index[0] += 1

    return prefixed("sim_episode_generate", time_ms(one, repeats=5, warmup=1))


BENCHMARKS = {"sim_render": bench_render, "sim_world": bench_world, "sim_episode": bench_episode}
