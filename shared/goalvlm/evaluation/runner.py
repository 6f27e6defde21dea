"""One GOAT-style episode on the in-process fast path: the simulator, the detector and reasoner backends
called directly, the same ``NavigationAgent``/``Team`` code the distributed agents run.

Rules (``goalvlm.metrics`` has the definitions): a subtask ends when any agent issues STOP (success is
judged at that agent) or when the per-subtask step budget runs out; the next subtask starts where the
team stands. Maps and the team's object memory persist across the subtasks of an episode.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from goalvlm.actions import Action
from goalvlm.agent import AgentObservation, NavigationAgent
from goalvlm.config import GoalVLMConfig
from goalvlm.evaluation.attribution import DetectionWatch, TargetEvidence, attribute_failure
from goalvlm.evaluation.ground_truth import SubtaskTruth
from goalvlm.evaluation.oracles import ORACLE_DETECTORS, ORACLE_REASONERS, Oracles
from goalvlm.geometry import MapFrame
from goalvlm.metrics import BUDGET_EXHAUSTED, STOP_CALLED, EpisodeResult, score_subtask
from goalvlm.perception import Detector, Reasoner
from goalvlm.team import Team

# a target "in view" for SearchPhases: a patch of about 6 x 6 pixels of the 160-pixel-wide processed frame
SIGHT_MIN_PIXELS = 40


def episode_id_for(options: dict[str, Any], index: int) -> str:
    """The episode's name in the run folder; a world other than the default is named, so that a paired
    comparison never pairs episodes of different worlds (the distributed runtime names them alike)."""
    seed = options.get("seed")
    name = f"{options['split']}-{index:04d}" if seed is None else f"{options['split']}-s{seed}-{index:04d}"
    world = options.get("world", "default")
    return name if world == "default" else f"{name}-{world}"


def config_for(options: dict[str, Any]) -> GoalVLMConfig:
    cfg = GoalVLMConfig.load(options.get("config"))
    cfg.policy.name = options.get("policy", cfg.policy.name)
    cfg.policy.use_reasoning = bool(options.get("reasoning", True))
    cfg.policy.use_memory = bool(options.get("memory", True))
    cfg.coordination.allocation = options.get("allocation", cfg.coordination.allocation)
    # an oracle is no config value (goalvlm.config.refuse_oracle): the configured backend stays, and for a reasoner
    # oracle it still answers everything but the frontier ranking
    if options.get("detector") not in ORACLE_DETECTORS:
        cfg.detector.backend = options.get("detector", cfg.detector.backend)
    if options.get("reasoner") not in ORACLE_REASONERS:
        cfg.reasoner.backend = options.get("reasoner", cfg.reasoner.backend)
    if options.get("step_budget") is not None:  # a budget given is the one used (the CLIs refuse 0)
        cfg.policy.step_budget = int(options["step_budget"])
    cfg.sim.num_agents = int(options.get("agents", cfg.sim.num_agents))
    return cfg


@dataclass
class EpisodeTrace:
    """What a picture of the episode needs."""

    trajectories: list[list[tuple[float, float]]] = field(default_factory=list)  # per agent, whole episode
    stops: list[dict[str, Any]] = field(default_factory=list)  # x, y, subtask, success
    fused: np.ndarray | None = None
    frame: MapFrame | None = None
    navigable: np.ndarray | None = None  # the simulator's navigable grid (ground truth, for the picture)
    nav_frame: MapFrame | None = None
    targets: list[dict[str, Any]] = field(default_factory=list)  # per subtask: goal text + target boxes


def _agent_observation(o) -> AgentObservation:
    return AgentObservation(rgb=o.rgb, depth=o.depth, pose=o.pose, intrinsics=o.intrinsics, step=o.step,
                            ground_truth=o.ground_truth, camera_height_m=o.camera_height_m,
                            elevation_rad=o.elevation_rad)


def make_backends(cfg: GoalVLMConfig, oracles: Oracles | None = None,
                  truth: SubtaskTruth | None = None) -> tuple[Detector, Reasoner | None]:
    """The team's detector and reasoner (``None`` where the policy asks none); an oracle in ``oracles`` reads
    ``truth``."""
    from goalvlm.backends import make_detector, make_reasoner

    oracles = oracles or Oracles()
    if oracles and truth is None:
        raise ValueError("an oracle needs the subtask's ground truth, which only the evaluation runner holds")
    # the sim detector's noise follows the world's seed (its ground truth)
    detector = (oracles.detector_for(truth, lambda: make_detector(cfg.detector)) if oracles.detector
                else make_detector(cfg.detector))
    reasoner = None
    if cfg.policy.name == "goalvlm" and cfg.policy.use_reasoning:
        reasoner = oracles.reasoner_for(truth, make_reasoner(cfg.reasoner))
    return detector, reasoner


def build_team(cfg: GoalVLMConfig, num_agents: int, seed: int,
               backends: tuple[Detector, Reasoner | None] | None = None) -> Team:
    """``backends``: the detector and reasoner to use (default: ``make_backends(cfg)``)."""
    from goalvlm.memory import ObjectMemory
    from goalvlm.text import get_text_encoder

    detector, reasoner = backends if backends is not None else make_backends(cfg)
    memory = ObjectMemory(get_text_encoder(), match_threshold=cfg.policy.memory_match_threshold,
                          relation_radius_m=cfg.policy.memory_relation_radius_m)
    frame = MapFrame.from_config(cfg.mapping)
    agents = [NavigationAgent(cfg, i, detector=detector, reasoner=reasoner, memory=memory.replica(), frame=frame,
                              seed=seed) for i in range(num_agents)]
    return Team(agents, memory=memory, allocation=cfg.coordination.allocation)


def build_world(cfg: GoalVLMConfig, episode, scene=None):
    """The simulator for ``episode``, as the evaluator runs it."""
    from goalvlm.sim.world import World

    scene = scene if scene is not None else episode.load_scene()
    # the sim detector answers from the instance ids and never looks at the image: skip the shading unless
    # the memory keeps the colours objects show
    color = cfg.detector.backend != "sim" or (cfg.policy.memory_colour_weight > 0 and cfg.policy.use_memory)
    return World(scene, cfg, num_agents=len(episode.start_poses), seed=episode.seed,
                 start_poses=episode.start_poses, color=color)


def run_episode(episode, cfg: GoalVLMConfig, episode_id: str | None = None,
                trace: EpisodeTrace | None = None, scene=None,
                choice_log: list | None = None, oracles: Oracles | None = None) -> tuple[EpisodeResult, dict[str, Any]]:
    """Run every subtask of ``episode`` (a ``goalvlm.sim.episodes.Episode``); returns the scored result
    and run statistics. ``scene`` saves regenerating the house when the caller has it. ``choice_log``
    collects every goalvlm frontier choice (``FrontierChoice``) with each frontier's geodesic distance to
    the goal filled in from the simulator (diagnostics: ``goalvlm.evaluation.scorers``). ``oracles``: the
    components replaced by ground truth (``goalvlm.evaluation.oracles``; upper bounds)."""
    scene = scene if scene is not None else episode.load_scene()
    num_agents = len(episode.start_poses)
    world = build_world(cfg, episode, scene)
    truth = SubtaskTruth(scene, world.nav, cfg.goal.success_radius_m)
    detector, reasoner = make_backends(cfg, oracles, truth)
    watch = DetectionWatch(detector)
    team = build_team(cfg, num_agents, episode.seed, backends=(watch, reasoner))
    # a confirmed goal this close to a target's surface succeeds when the agent STOPs at the stop radius from it
    reach_m = cfg.goal.success_radius_m - cfg.planning.stop_radius_m
    if choice_log is not None:
        for agent in team.agents:
            agent.choice_log = choice_log
    if cfg.detector.backend == "sim":
        # one batched encoding of every label the simulated detector will compare prompts with
        from goalvlm.text import get_text_encoder

        texts = {t for inst in scene.instances.values() for t in (inst.category, inst.description) if t}
        get_text_encoder().encode(sorted(texts) + [t.goal_text for t in episode.tasks])
    budget = cfg.policy.step_budget
    episode_id = episode_id or episode.episode_id
    if trace is not None:
        trace.trajectories = [[(p[0], p[1])] for p in world.poses]
        trace.frame = team.agents[0].frame
        trace.navigable = world.nav.navigable
        trace.nav_frame = world.nav.frame
        for task in episode.tasks:
            boxes = []
            for iid in task.instance_ids:
                inst = scene.instances.get(iid)
                if inst is not None:
                    boxes.append([float(inst.bbox_min[0]), float(inst.bbox_min[1]),
                                  float(inst.bbox_max[0]), float(inst.bbox_max[1])])
            trace.targets.append({"goal": task.goal_text, "boxes": boxes})
    subtasks = []
    agent_steps = 0
    for position, task in enumerate(episode.tasks):
        goal_text = task.goal_text
        team.start_subtask(goal_text)
        targets = list(task.instance_ids)
        truth.begin(goal_text, task.category, targets)
        watch.begin(goal_text, targets)
        evidence = TargetEvidence()
        at_target = _AtTarget(world, targets, reach_m)
        geodesic_start = min(world.geodesic_to_goal(i, targets) for i in range(num_agents))
        positions = [[(p[0], p[1]) for p in world.poses]]
        stopper: int | None = None
        phases = SearchPhases()
        for step in range(1, budget + 1):
            observations = [_agent_observation(world.observe(i)) for i in range(num_agents)]
            actions = team.step(observations)
            phases.update(step, observations, targets, team)
            evidence.update(step, watch.on_target,
                            evidence.target_confirmed_step is None and at_target.confirmed_by(team))
            if choice_log:
                field = None
                for choice in reversed(choice_log):
                    if choice.goal_m is not None:
                        break
                    if field is None:
                        field = world.nav.distance_field(targets, radius=cfg.goal.success_radius_m)
                    choice.goal_m = [float(world.nav.distance_at(field, x, y)) for x, y in choice.world_xy]
                    choice.position = position
            agent_steps += num_agents
            if Action.STOP in actions:
                stopper = actions.index(Action.STOP)
                break
            world.step(dict(enumerate(actions)))
            positions.append([(p[0], p[1]) for p in world.poses])
            if trace is not None:
                for i, p in enumerate(world.poses):
                    trace.trajectories[i].append((p[0], p[1]))
        success = False
        matched = None
        if stopper is not None:
            d = world.distance_to_instances(stopper, targets)
            success = bool(d <= cfg.goal.success_radius_m)
            if success:
                matched = _nearest_instance(world, stopper, targets)
            if trace is not None:
                x, y, _ = world.pose(stopper)
                trace.stops.append({"x": x, "y": y, "subtask": position, "success": success})
        per_agent_dtg = [world.geodesic_to_goal(i, targets) for i in range(num_agents)]
        states = [a.state for a in team.agents]
        stop_goal = states[stopper].goal_world if stopper is not None else None
        failure = attribute_failure(
            success=success, stop_reason=STOP_CALLED if stopper is not None else BUDGET_EXHAUSTED,
            seen=phases.first_sight_step is not None, detected=evidence.target_detection_step is not None,
            confirmed=evidence.target_confirmed_step is not None,
            stopped_at_target=None if stop_goal is None else at_target(stop_goal))
        subtasks.append(score_subtask(
            episode_id=episode_id, position=position, category=task.category, kind=task.kind, success=success,
            geodesic_start=geodesic_start, positions=np.asarray(positions), per_agent_dtg=per_agent_dtg,
            stop_reason=STOP_CALLED if stopper is not None else BUDGET_EXHAUSTED, goal_text=goal_text,
            matched_instance=matched, step_budget=budget,
            extra={
                "stop_agent": stopper,
                "stop_step": step if stopper is not None else None,
                "stop_why": states[stopper].why if stopper is not None else "",
                "goal_source": states[stopper].goal_source if stopper is not None else None,
                "degraded": sorted({k for s in states for k in s.degraded}),
                "goal_detections": sum(s.goal_detections for s in states),
                "goal_rejections": {k: sum(s.goal_rejections.get(k, 0) for s in states)
                                    for k in sorted({k for s in states for k in s.goal_rejections})},
                **dataclasses.asdict(phases),
                **dataclasses.asdict(evidence),
                "failure": failure,
                **_stopped_at(scene, states[stopper].goal_world if stopper is not None and not success else None),
            },
        ))
    if trace is not None:
        trace.fused = team.fused
    stats = {
        "agent_steps": agent_steps,
        "memory_hits": sum(a.state.memory_hits for a in team.agents),
        "memory_rejections": sum(a.state.memory_rejections for a in team.agents),
        "replans": sum(a.state.replans for a in team.agents),
    }
    scene_name = str(episode.scene.get("seed", episode.scene))
    result = EpisodeResult(episode_id=episode_id, subtasks=subtasks, scene=scene_name, num_agents=num_agents,
                           seed=episode.seed)
    return result, stats


@dataclass
class SearchPhases:
    """When, in a subtask's steps (1-based, as ``steps`` counts them), the team first had a target in view,
    first detected the goal prompt, and first held a confirmed goal (``None``: never). Where a team's steps go
    -- seeing, confirming, walking -- is what tells a team size or a policy change apart (simulator ground
    truth: the judge's view, never the policy's)."""

    first_sight_step: int | None = None  # some agent's frame holds SIGHT_MIN_PIXELS of a target instance
    first_goal_detection_step: int | None = None  # some agent's detector fired on the goal prompt (anything)
    confirmed_step: int | None = None  # some agent's GoalProjector confirmed a goal (right or wrong)

    def update(self, step: int, observations: list[AgentObservation], targets: list[int], team: Team) -> None:
        if self.first_sight_step is None and any(
                o.ground_truth is not None
                and np.count_nonzero(np.isin(o.ground_truth.instance_ids, targets)) >= SIGHT_MIN_PIXELS
                for o in observations):
            self.first_sight_step = step
        if self.first_goal_detection_step is None and any(a.state.goal_detections for a in team.agents):
            self.first_goal_detection_step = step
        if self.confirmed_step is None and any(a.projector.confirmed is not None for a in team.agents):
            self.confirmed_step = step


class _AtTarget:
    """Whether a goal point lies within ``reach_m`` of a target's surface (floor plane), each point measured once."""

    def __init__(self, world, targets: list[int], reach_m: float) -> None:
        self._world, self._targets, self._reach = world, targets, reach_m
        self._known: dict[tuple[float, float], bool] = {}

    def __call__(self, xy: tuple[float, float]) -> bool:
        key = (float(xy[0]), float(xy[1]))
        if key not in self._known:
            self._known[key] = self._world.nav.distance_to_instances(key[0], key[1], self._targets) <= self._reach
        return self._known[key]

    def confirmed_by(self, team: Team) -> bool:
        """Does some agent hold a confirmed goal at a target now?"""
        return any(a.projector.confirmed is not None and self(a.projector.confirmed.centroid_world)
                   for a in team.agents)


def _stopped_at(scene, goal_world: tuple[float, float] | None) -> dict[str, Any]:
    """What a STOP away from every target took for the goal: the scene object whose footprint (bounding box
    on the floor) is nearest the stopping agent's goal point -- of footprints holding it, the smallest (the
    cushion, not the sofa it lies on) -- and how far that point is from it (simulator ground truth, for the
    failure breakdown; empty when there is no such STOP)."""
    if goal_world is None or not scene.instances:
        return {}
    x, y = goal_world
    best, best_key = None, (math.inf, math.inf)
    for inst in scene.instances.values():
        (x0, y0), (x1, y1) = inst.bbox_min[:2], inst.bbox_max[:2]
        key = (math.hypot(max(x0 - x, 0.0, x - x1), max(y0 - y, 0.0, y - y1)), (x1 - x0) * (y1 - y0))
        if key < best_key:
            best, best_key = inst, key
    return {"stopped_at_category": best.category, "stopped_at_m": round(best_key[0], 3)}


def _nearest_instance(world, agent_id: int, targets: list[int]) -> int | None:
    best, best_d = None, math.inf
    for t in targets:
        d = world.distance_to_instances(agent_id, [t])
        if d < best_d:
            best, best_d = t, d
    return best


def load_episode(options: dict[str, Any], index: int):
    """Episode ``index`` of ``options["split"]`` in ``options["world"]`` (cut to ``max_subtasks``) and its
    house, generated once."""
    from goalvlm.sim.episodes import generate_episode, world_setting

    world = options.get("world", "default")
    setting = world_setting(world)
    houses: dict[int, Any] = {}

    def house(seed: int):
        if seed not in houses:
            houses[seed] = setting.make_house(seed)
        return houses[seed]

    episode = generate_episode(options["split"], index, num_agents=int(options["agents"]), seed=options.get("seed"),
                               house=house, world=world)
    if options.get("max_subtasks"):
        episode = dataclasses.replace(episode, tasks=list(episode.tasks)[: int(options["max_subtasks"])])
    return episode, next(iter(houses.values()))


def play_episode_job(index: int, options: dict[str, Any],
                     draw_trajectory: bool = False) -> tuple[dict[str, Any], bytes | None]:
    """Generate episode ``index`` of the split and run it: its record and, when drawn, its picture as PNG bytes
    (for the record's ``trajectory_picture``, a path relative to the run folder)."""
    cfg = config_for(options)
    t0 = time.perf_counter()
    episode, scene = load_episode(options, index)
    episode_id = episode_id_for(options, index)
    trace = EpisodeTrace() if draw_trajectory else None
    result, stats = run_episode(episode, cfg, episode_id=episode_id, trace=trace, scene=scene,
                                oracles=Oracles.from_options(options))
    wall = time.perf_counter() - t0
    record = result.to_dict()
    record.update({"index": index, "wall_s": wall, **stats})
    picture = None
    if trace is not None:
        from goalvlm.evaluation.pictures import episode_png

        picture = episode_png(episode, trace, result)
        record["trajectory_picture"] = str(trajectory_picture_path(episode_id))
    return _json_safe(record), picture


def trajectory_picture_path(episode_id: str) -> Path:
    """Where an episode's picture lies in the run folder."""
    return Path("trajectories") / f"{episode_id}.png"


def run_episode_job(index: int, options: dict[str, Any], draw_trajectory: bool = False,
                    out: str | None = None) -> dict[str, Any]:
    """The worker entry of ``goalvlm eval``'s local pool: run episode ``index``, draw it into ``out``, return
    its record."""
    record, picture = play_episode_job(index, options, draw_trajectory=draw_trajectory and out is not None)
    if picture is not None:
        path = Path(out) / record["trajectory_picture"]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(picture)
    return record


def _json_safe(obj: Any) -> Any:
    """Strict JSON: infinities (unreachable distances) become null."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        return _json_safe(obj.item())
    return obj
