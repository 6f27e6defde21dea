"""N agents in one scene: discrete actions with collisions, RGB-D observations in which agents see each other.

Dynamics (GOAT-Bench / the paper): ``FORWARD`` moves ``planning.forward_step_m`` (0.25 m) along the heading,
``TURN_LEFT/RIGHT`` turn ``planning.turn_deg`` (30 deg), the ``_S`` variants ``planning.small_turn_deg``
(10 deg), ``STOP`` does nothing to the pose. A forward step is checked at points every half grid cell
along it; if any point is off the navigable footprint (which already keeps ``agent_radius`` from
obstacles) or within two radii of another agent, the agent **does not move at all** (no sliding) and the
step reports ``collided``. Agents act in id order within one :meth:`World.step`, each against the others'
latest poses, so a step is deterministic.

Optional actuation noise (``sim.actuation_noise``) is Gaussian and seeded: the forward distance, a
lateral slip and the heading change get independent noise (see :class:`ActuationNoise`).

Each agent is drawn in the others' frames as a cylinder of ``agent_radius`` and ``agent_height`` with
instance id ``-(agent_id + 1)`` (:func:`goalvlm.sim.render.agent_instance_id`); its ground-truth
``InstanceInfo`` has category ``"robot"``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from goalvlm.actions import Action
from goalvlm.config import GoalVLMConfig
from goalvlm.geometry import CameraIntrinsics, wrap_angle
from goalvlm.perception import GroundTruth, InstanceInfo
from goalvlm.sim.navigation import NavigationGrid
from goalvlm.sim.render import OtherAgent, Renderer, agent_id_from_instance, agent_instance_id

AGENT_HEIGHT_M = 1.41  # GOAT-Bench / HM3D agent body height; the camera sits at 1.31 m
ROBOT_CATEGORY = "robot"


@dataclass(frozen=True)
class ActuationNoise:
    """Standard deviations of the seeded Gaussian actuation noise."""

    forward_sigma_m: float = 0.025  # on the distance of a FORWARD step
    lateral_sigma_m: float = 0.01  # sideways slip on a FORWARD step
    heading_sigma_deg: float = 1.0  # on the heading change of any moving action (turns and FORWARD)


@dataclass
class Observation:
    """What one agent's sensor delivers at one step (plus the simulator-only ground-truth block)."""

    agent_id: int
    step: int
    rgb: np.ndarray | None  # (H, W, 3) uint8; None from a world built with color=False
    depth: np.ndarray  # (H, W) float32 metres along the optical axis, 0 = invalid
    instance_ids: np.ndarray  # (H, W) int32, see goalvlm.sim.render
    pose: tuple[float, float, float]  # x, y, theta of the body (world frame)
    intrinsics: CameraIntrinsics
    camera_height_m: float
    elevation_rad: float
    ground_truth: GroundTruth  # simulation only: never for the policy, only for the sim detector and judge


@dataclass
class StepResult:
    agent_id: int
    action: Action
    moved_m: float  # displacement of the body this step
    collided: bool  # a FORWARD step was blocked (the agent stayed where it was)
    pose: tuple[float, float, float]  # after the step


@dataclass
class AgentState:
    x: float
    y: float
    theta: float
    collisions: int = 0
    distance_m: float = 0.0
    history: list[tuple[float, float, float]] = field(default_factory=list)

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.theta)


MAX_SPREAD_FACTOR = 4  # teammates that do not fit within spread_m of the first agent go up to 4 x as far


def place_agents(nav: NavigationGrid, num_agents: int, rng: np.random.Generator, spread_m: float = 1.0,
                 component: int | None = None, max_tries: int = 200) -> list[tuple[float, float, float]]:
    """Start poses for ``num_agents`` near each other: all on navigable cells of one connected component
    (the largest unless given), within ``spread_m`` of the first, at least two radii (+5 cm) apart, random
    headings."""
    if num_agents < 1:
        raise ValueError(f"need at least one agent, got {num_agents}")
    comp = nav.largest_component() if component is None else component
    if comp == 0:
        raise ValueError("the scene has no navigable area to place agents on")
    for _ in range(max_tries):
        x0, y0 = nav.random_navigable_point(rng, comp)
        poses = _place_teammates(nav, [(x0, y0, float(rng.uniform(-math.pi, math.pi)))], num_agents, rng,
                                 spread_m, comp, max_tries)
        if len(poses) == num_agents:
            return _as_poses(poses)
    raise ValueError(f"could not place {num_agents} agents within {spread_m} m of each other")


def add_teammates(nav: NavigationGrid, poses: Sequence[tuple[float, float, float]], num_agents: int,
                  rng: np.random.Generator, spread_m: float = 1.0,
                  max_tries: int = 2000) -> list[tuple[float, float, float]]:
    """``poses`` and more agents placed as ``place_agents`` places them (within ``spread_m`` of the first
    pose, on its connected component), up to ``num_agents`` in all; the given poses are kept as they are.
    Where a large team does not fit that close (a narrow hallway), the circle widens by ``spread_m`` at a
    time, up to ``MAX_SPREAD_FACTOR`` times it."""
    if not poses:
        raise ValueError("need the first agent's pose to place teammates around")
    comp = nav.component_at(poses[0][0], poses[0][1])
    out = list(poses)
    for k in range(1, MAX_SPREAD_FACTOR + 1):
        out = _place_teammates(nav, out, num_agents, rng, spread_m * k, comp, max_tries)
        if len(out) >= num_agents:
            return _as_poses(out)
    raise ValueError(f"could not place {num_agents} agents within {spread_m * MAX_SPREAD_FACTOR} m of each other")


def _as_poses(poses: list) -> list[tuple[float, float, float]]:
    return [(float(x), float(y), float(wrap_angle(t))) for x, y, t in poses]


def _place_teammates(nav: NavigationGrid, poses: list, num_agents: int, rng: np.random.Generator, spread_m: float,
                     comp: int, max_tries: int) -> list:
    """Appends poses around ``poses[0]`` to ``poses`` (in place) until there are ``num_agents`` or the tries
    run out."""
    min_gap = 2.0 * nav.agent_radius + 0.05
    x0, y0 = poses[0][0], poses[0][1]
    for _ in range(max_tries):
        if len(poses) >= num_agents:
            break
        ang, r = rng.uniform(0, 2 * math.pi), rng.uniform(min_gap, max(spread_m, min_gap * 1.01))
        x, y = x0 + r * math.cos(ang), y0 + r * math.sin(ang)
        if nav.component_at(x, y) != comp:
            continue
        if all(math.hypot(x - px, y - py) >= min_gap for px, py, _ in poses):
            poses.append((x, y, float(rng.uniform(-math.pi, math.pi))))
    return poses


class World:
    """The simulator of one scene: ``observe`` renders, ``step`` moves. See the module doc for the rules."""

    def __init__(
        self,
        scene,
        cfg: GoalVLMConfig | None = None,
        num_agents: int | None = None,
        seed: int | None = None,
        start_poses: Sequence[tuple[float, float, float]] | None = None,
        navigation: NavigationGrid | None = None,
        renderer: Renderer | None = None,
        noise: ActuationNoise | None = None,
        agent_height_m: float = AGENT_HEIGHT_M,
        color: bool = True,
    ):
        """``color=False``: observations carry no RGB image (``rgb`` is None; depth, instance ids and ground
        truth are the same), which saves the shading when only the sim detector looks at them."""
        self.cfg = cfg or GoalVLMConfig()
        self.color = bool(color)
        self.scene = scene
        self.num_agents = int(self.cfg.sim.num_agents if num_agents is None else num_agents)
        if self.num_agents < 1:
            raise ValueError(f"need at least one agent, got {self.num_agents}")
        self.seed = int(self.cfg.sim.seed if seed is None else seed)
        self.rng = np.random.default_rng(self.seed)
        plan = self.cfg.planning
        self.agent_radius = float(plan.agent_radius_m)
        self.agent_height = float(agent_height_m)
        self.nav = navigation or NavigationGrid(scene, resolution=self.cfg.mapping.resolution_m,
                                                agent_radius=self.agent_radius, agent_height=self.agent_height)
        self.intrinsics = CameraIntrinsics.from_config(self.cfg.camera)
        self.renderer = renderer or Renderer(scene, self.intrinsics, depth_quantum_m=self.cfg.sim.depth_quantum_m)
        self.intrinsics = self.renderer.intr
        self.camera_height = float(self.cfg.camera.height_m)
        self.elevation = math.radians(self.cfg.camera.elevation_deg)
        self.noise = noise if noise is not None else (ActuationNoise() if self.cfg.sim.actuation_noise else None)
        self.step_count = 0
        self._infos: dict[int, InstanceInfo] = (
            scene.instance_infos() if hasattr(scene, "instance_infos")
            else {i: inst.to_info() for i, inst in getattr(scene, "instances", {}).items()}
        )
        poses = list(start_poses) if start_poses is not None else place_agents(self.nav, self.num_agents, self.rng)
        if len(poses) != self.num_agents:
            raise ValueError(f"{len(poses)} start poses for {self.num_agents} agents")
        self.agents: list[AgentState] = []
        for k, p in enumerate(poses):
            x, y, th = (float(v) for v in p)
            if not self.nav.is_navigable(x, y):
                raise ValueError(f"start pose of agent {k} ({x:.2f}, {y:.2f}) is not on the navigable footprint")
            self.agents.append(AgentState(x, y, float(wrap_angle(th)), history=[(x, y, float(wrap_angle(th)))]))
        for i in range(self.num_agents):
            for j in range(i):
                if self._too_close(self.agents[i].x, self.agents[i].y, j):
                    raise ValueError(f"start poses of agents {j} and {i} overlap")

    # ------------------------------------------------------------------ state
    @property
    def poses(self) -> list[tuple[float, float, float]]:
        return [a.pose for a in self.agents]

    def pose(self, agent_id: int) -> tuple[float, float, float]:
        return self._agent(agent_id).pose

    def _agent(self, agent_id: int) -> AgentState:
        if not 0 <= int(agent_id) < self.num_agents:
            raise ValueError(f"no agent {agent_id} (this world has {self.num_agents})")
        return self.agents[int(agent_id)]

    def add_agent(self, pose: tuple[float, float, float]) -> int:
        """A robot that joins the scene at ``pose`` (navigable, clear of the others); returns its agent id,
        the next one. It acts from the next ``step`` on."""
        x, y, th = (float(v) for v in pose)
        if not self.nav.is_navigable(x, y):
            raise ValueError(f"pose ({x:.2f}, {y:.2f}) of a new agent is not on the navigable footprint")
        if any(self._too_close(x, y, k) for k in range(self.num_agents)):
            raise ValueError(f"pose ({x:.2f}, {y:.2f}) of a new agent overlaps another agent")
        th = float(wrap_angle(th))
        self.agents.append(AgentState(x, y, th, history=[(x, y, th)]))
        self.num_agents += 1
        return self.num_agents - 1

    def _too_close(self, x: float, y: float, other: int) -> bool:
        o = self.agents[other]
        return math.hypot(x - o.x, y - o.y) < 2.0 * self.agent_radius

    def other_agents(self, agent_id: int) -> list[OtherAgent]:
        return [OtherAgent(a.x, a.y, self.agent_radius, self.agent_height, k)
                for k, a in enumerate(self.agents) if k != agent_id]

    # ------------------------------------------------------------------ sensing
    def observe(self, agent_id: int) -> Observation:
        agent = self._agent(agent_id)
        frame = self.renderer.render(agent.pose, self.camera_height, self.elevation, self.other_agents(agent_id),
                                     color=self.color)
        visible = np.unique(frame.instance_ids)
        infos: dict[int, InstanceInfo] = {}
        for iid in visible.tolist():
            if iid > 0 and iid in self._infos:
                infos[iid] = self._infos[iid]
            elif iid < 0:
                other = agent_id_from_instance(iid)
                infos[iid] = InstanceInfo(instance_id=iid, category=ROBOT_CATEGORY, description=f"robot {other}")
        gt = GroundTruth(instance_ids=frame.instance_ids, instances=infos, depth=frame.depth, noise_seed=self.seed)
        return Observation(
            agent_id=int(agent_id), step=self.step_count, rgb=frame.rgb, depth=frame.depth,
            instance_ids=frame.instance_ids, pose=agent.pose, intrinsics=self.intrinsics,
            camera_height_m=self.camera_height, elevation_rad=self.elevation, ground_truth=gt,
        )

    def observe_all(self) -> dict[int, Observation]:
        return {k: self.observe(k) for k in range(self.num_agents)}

    # ------------------------------------------------------------------ acting
    def step(self, actions: Mapping[int, Action | int]) -> dict[int, StepResult]:
        """Apply one action per listed agent (agents not listed stay put) and advance the step counter."""
        parsed: dict[int, Action] = {}
        for agent_id, action in actions.items():
            self._agent(agent_id)
            try:
                parsed[int(agent_id)] = Action(int(action))
            except (ValueError, TypeError) as exc:
                raise ValueError(f"agent {agent_id}: not an action: {action!r}") from exc
        results = {k: self._apply(k, parsed[k]) for k in sorted(parsed)}
        self.step_count += 1
        return results

    def _apply(self, agent_id: int, action: Action) -> StepResult:
        agent = self.agents[agent_id]
        plan = self.cfg.planning
        collided, moved = False, 0.0
        if action.is_turn:
            big = action in (Action.TURN_LEFT, Action.TURN_RIGHT)
            angle = math.radians(plan.turn_deg if big else plan.small_turn_deg) * action.turn_sign()
            if self.noise is not None:
                angle += math.radians(self.rng.normal(0.0, self.noise.heading_sigma_deg))
            agent.theta = float(wrap_angle(agent.theta + angle))
        elif action == Action.FORWARD:
            dist, lateral, dtheta = float(plan.forward_step_m), 0.0, 0.0
            if self.noise is not None:
                dist += self.rng.normal(0.0, self.noise.forward_sigma_m)
                lateral = self.rng.normal(0.0, self.noise.lateral_sigma_m)
                dtheta = math.radians(self.rng.normal(0.0, self.noise.heading_sigma_deg))
            c, s = math.cos(agent.theta), math.sin(agent.theta)
            tx = agent.x + dist * c - lateral * s
            ty = agent.y + dist * s + lateral * c
            if self.path_is_free(agent_id, (agent.x, agent.y), (tx, ty)):
                moved = math.hypot(tx - agent.x, ty - agent.y)
                agent.x, agent.y = tx, ty
                agent.theta = float(wrap_angle(agent.theta + dtheta))
            else:
                collided = True
                agent.collisions += 1
        agent.distance_m += moved
        agent.history.append(agent.pose)
        return StepResult(agent_id, action, moved, collided, agent.pose)

    def path_is_free(self, agent_id: int, start: tuple[float, float], end: tuple[float, float]) -> bool:
        """Whether agent ``agent_id`` can slide its body from ``start`` to ``end`` without touching an
        obstacle or another agent (checked every half grid cell)."""
        (x0, y0), (x1, y1) = start, end
        length = math.hypot(x1 - x0, y1 - y0)
        n = max(1, int(math.ceil(length / (0.5 * self.nav.resolution))))
        f = np.arange(1, n + 1) / n
        xs, ys = x0 + f * (x1 - x0), y0 + f * (y1 - y0)
        if not np.all(self.nav.is_navigable(xs, ys)):
            return False
        for k, other in enumerate(self.agents):
            if k == agent_id:
                continue
            d = np.hypot(xs - other.x, ys - other.y)
            d0 = math.hypot(x0 - other.x, y0 - other.y)
            if d0 >= 2.0 * self.agent_radius:
                if (d < 2.0 * self.agent_radius).any():
                    return False
            elif d[-1] <= d0:  # already overlapping (placed so by hand): only moving apart is allowed
                return False
        return True

    # ------------------------------------------------------------------ judging helpers
    def distance_to_instances(self, agent_id: int, instance_ids: Sequence[int]) -> float:
        """Horizontal Euclidean distance from the agent to the nearest surface point of the instances."""
        a = self._agent(agent_id)
        return self.nav.distance_to_instances(a.x, a.y, instance_ids)

    def geodesic_to_goal(self, agent_id: int, instance_ids: Sequence[int], radius: float | None = None) -> float:
        """Geodesic distance from the agent to the success region of the instances (0 inside it)."""
        a = self._agent(agent_id)
        r = self.cfg.goal.success_radius_m if radius is None else radius
        return self.nav.geodesic_distance((a.x, a.y), instance_ids, radius=r)


__all__ = [
    "AGENT_HEIGHT_M", "ActuationNoise", "AgentState", "Observation", "StepResult", "World", "agent_instance_id",
    "add_teammates",
    "place_agents",
]
