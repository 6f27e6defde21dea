"""One typed configuration for the whole system.

Every constant of the GoalVLM method is a named default here; each method field's comment says what it does and
whether it is a constant of the paper, a heuristic of this implementation that is on, or a switch kept off by
default. The measured history of the settings lives in docs/experiments.md. A config is loaded from an optional
YAML file and then from the environment, which overrides the file.

Naming scheme of the environment (one for the method, one for process wiring):

- ``GOALVLM_<SECTION>__<FIELD>`` sets one field of this config, e.g. ``GOALVLM_MAPPING__RESOLUTION_M=0.1``
  (``GOALVLM_<SECTION>`` alone takes a whole section as JSON);
- ``GOALVLM_RUNTIME_<NAME>`` is a setting of the distributed runtime (``goalvlm.runtime.settings``), not of
  this config;
- ``GOALVLM_MODELS_DIR`` and ``GOALVLM_RECORDINGS_DIR`` are read by ``compose.yaml`` on the host
  (``NOT_CONFIG_VARIABLES``).

Nothing is silently ignored: an unknown key of a YAML file or of the arguments, and any other ``GOALVLM_``
variable, raise ``UnknownConfigKey`` (a ``ValueError``) naming the nearest valid key; names of backends,
policies and modes are ``Literal`` types, so a misspelled value is refused by validation.
"""

from __future__ import annotations

import difflib
import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal, get_args

import yaml
from pydantic import BaseModel, ConfigDict, Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

# the names a config may give; the CLIs take their ``choices`` from these (``typing.get_args``)
PolicyName = Literal["goalvlm", "nearest-frontier", "random"]  # goalvlm.agent.POLICIES
Allocation = Literal["greedy", "optimal", "none"]  # goalvlm.coordination.allocate
DetectorBackend = Literal["sim", "sam3", "http"]  # goalvlm.backends.DETECTORS
ReasonerBackend = Literal["prior", "openai", "transformers", "http"]  # goalvlm.backends.REASONERS
# upper bounds that read the simulator's ground truth (goalvlm.evaluation.oracles): goalvlm eval's --detector and
# --reasoner take them, a config never does, so no service can be started with one
OracleDetector = Literal["oracle", "oracle-confirmation"]  # goalvlm.evaluation.oracles.ORACLE_DETECTORS
OracleReasoner = Literal["oracle-semantic", "oracle-geodesic"]  # goalvlm.evaluation.oracles.ORACLE_REASONERS
ChainMode = Literal["all", "chain"]  # goalvlm.backends.prompt_chain
BusMode = Literal["peer", "client"]  # goalvlm.bus.make_config
FrameSource = Literal["recording", "realsense", "none"]  # goalvlm.drone.sources.open_source; none: no camera
PoseSource = Literal["vehicle", "recording"]
MocapForward = Literal["none", "vision_position_estimate", "odometry"]
RGBCodec = Literal["zlib", "png", "jpeg"]  # goalvlm.messages.Observation.rgb_codec

ENV_PREFIX = "GOALVLM_"
RUNTIME_ENV_PREFIX = "GOALVLM_RUNTIME_"  # goalvlm.runtime.settings.RuntimeSettings checks these
# GOALVLM_ variables that are no setting of either: compose.yaml reads them on the host (volume sources)
NOT_CONFIG_VARIABLES = frozenset({"GOALVLM_MODELS_DIR", "GOALVLM_RECORDINGS_DIR"})


class UnknownConfigKey(ValueError):
    """A config file, the arguments or the environment name a setting that does not exist."""


def nearest_name(name: str, candidates: Iterable[str]) -> str | None:
    """The candidate most like ``name`` (``difflib``), however far; None when there is none."""
    found = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.0)
    return found[0] if found else None


def unknown_names_message(kind: str, unknown: list[tuple[str, str | None]], where: str) -> str:
    """One line: ``unknown config key 'a.b' in FILE; did you mean 'a.c'?`` (several: all of them)."""
    def hint(suggestion: str | None) -> str:
        return f"did you mean {suggestion!r}?" if suggestion else "there is no such setting"

    if len(unknown) == 1:
        name, suggestion = unknown[0]
        return f"unknown {kind} {name!r} in {where}; {hint(suggestion)}"
    listed = ", ".join(f"{name!r} ({hint(suggestion)})" for name, suggestion in unknown)
    return f"unknown {kind}s in {where}: {listed}"


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False)


def refuse_oracle(kind: str, value: Any, oracles: tuple[str, ...]) -> Any:
    """``value`` unless it names an oracle: those read the simulator's ground truth, which only the evaluation
    runner holds, so a config (and with it every service) must not name one."""
    if isinstance(value, str) and value in oracles:
        raise ValueError(f"{value!r} is an upper bound that reads the simulator's ground truth: only "
                         f"goalvlm eval --{kind} {value} runs it, never a config or a service")
    return value


# The method's sections (camera to coordination) tag each field's comment:
#   [paper]  a constant of the paper's method or of GOAT-Bench;
#   [on]     a heuristic or constant this implementation adds to the paper, in use by default;
#   [off]    a switch kept off by default (or an option other than the default): the comment says what it would do.
# The sections after them (detector to gateway) wire the backends, the simulator, the bus and the drones.


class CameraConfig(_Section):
    """The RGB-D sensor and how its frames are processed (GOAT-Bench / paper defaults)."""

    sensor_width: int = 360  # [paper] W_s, portrait sensor
    sensor_height: int = 640  # [paper] H_s
    processed_width: int = 160  # [paper] W_p, frames are resized (non-uniformly) to this
    processed_height: int = 120  # [paper] H_p
    hfov_deg: float = 42.0  # [paper] horizontal field of view
    height_m: float = 1.31  # [paper] h_s, camera height above the floor
    elevation_deg: float = 0.0  # [paper] camera pitch, positive looks up
    min_depth_m: float = 0.5  # [paper] depth readings nearer than this are invalid
    max_depth_m: float = 5.0  # [paper] depth readings farther than this are invalid


class MappingConfig(_Section):
    # the bird's-eye obstacle / explored map
    resolution_m: float = 0.05  # [paper] 5 cm cells
    map_size_cells: int = 480  # [paper] 480 x 480 = 24 m x 24 m
    vision_range_m: float = 5.0  # [paper] depth points farther than this from the camera are not mapped
    obstacle_min_height_m: float = 0.25  # [paper] band bottom
    obstacle_height_margin_m: float = 0.50  # [paper] band top = camera height + margin
    obstacle_threshold: float = 1.0  # [paper] tau_obs: points per column in the band
    explored_threshold: float = 1.0  # [paper] tau_exp: points per column at any height mark the cell explored
    floor_tolerance_m: float = 0.10  # points below this count as floor for the free-space mark (read by no module yet)
    num_semantic_channels: int = 0  # [on] semantic map channels (the goalvlm agent adds one for tall obstacles)


class GoalConfig(_Section):
    # how detections of the goal become a confirmed goal on the map, and when the agent has found it
    detection_threshold: float = 0.30  # [paper] tau_det
    confirmations: int = 2  # [paper] N_confirm consecutive consistent detections
    same_place_radius_m: float = 0.75  # [on] two detections "land in the same place"
    depth_percentile_low: float = 10.0  # [on] inlier band of depths inside a mask
    depth_percentile_high: float = 60.0  # [on] (its upper percentile)
    depth_inlier_margin_m: float = 0.30  # [on] the band widened by this on both sides
    # [off] split a mask at a jump of more than this between sorted depths and keep only the surface holding the
    # median depth, so an occluder in front does not pull the goal's cells towards the agent (None: no split)
    depth_gap_m: float | None = Field(None, gt=0.0)
    # [on] masks are eroded by this many pixels before projection: boundary pixels belong to the neighbours
    mask_erode_px: int = Field(2, ge=0)
    mask_core_min_pixels: int = Field(12, ge=1)  # [on] a core smaller than max(this, mask / 4): project it whole
    # [on] a confirmed goal's cells are those at least this many of its observations put it in (the best-supported
    # while none has that many; 1: all), so one frame's mask bleeding onto a neighbour does not move the stop
    cell_min_support: int = Field(2, ge=1)
    wall_check: bool = True  # [on] reject goal points seen through a mapped wall (mirrors, glass)
    floor_height_m: float = 0.05  # [on] goal-mask points below this are floor bleeding, not the object
    wall_check_margin_m: float = 0.3  # [on] a blocking wall must lie at least this far in front of the point
    # [on] the wall check ignores tall cells within an agent body of where any agent stood: a teammate, not a wall
    wall_check_skips_trails: bool = True
    # [on] the wall check counts only obstacles a ray passes through and comes out of, not the wall a mirror hangs on
    wall_check_crossed_only: bool = True
    success_radius_m: float = 1.0  # [paper] GOAT-Bench: a STOP within this of a target instance succeeds
    # [on] a description goal ("the small grey rug next to the bed") counts only where its head noun ("rug") is
    # detected on the same mask and the description scores at least description_score_ratio of it
    verify_descriptions: bool = True
    description_score_ratio: float = Field(0.97, gt=0, le=1)  # [on] other rugs score lower for the description
    description_mask_iou: float = Field(0.5, gt=0, le=1)  # [on] the least mask overlap (mask_overlap) of one object
    # [off] "smaller": two prompts' masks are one object by their intersection over the smaller mask, not the IoU
    # ("iou"; used by the head noun check, competitors, memory labels): kinder to a small object's jittery masks
    mask_overlap: Literal["iou", "smaller"] = "iou"
    # [on] drop a goal detection when another landmark prompt (no broader or narrower name of the goal) scores the
    # same mask so much higher that score x competitor_ratio still beats the goal's: a kitchen sink for a bathroom one
    reject_competitors: bool = True
    competitor_ratio: float = Field(0.9, gt=0, le=1)
    # [on] a compound name ("glass door") is also prompted by its last word ("door"), which vetoes it as a competitor
    # does: a plain door is a fair "glass door" to a text-prompted detector but a far better "door"
    reject_broader_name: bool = True
    # [off] at a confirmed description goal, refuse it and explore on when the team memory holds none of the landmarks
    # it names within relation_radius_m, after relation_look_turns turns on the spot (needs the memory)
    check_relations: bool = False
    relation_radius_m: float = Field(2.5, gt=0)  # [off] with check_relations: how near a named landmark must be
    relation_look_turns: int = Field(12, ge=0)  # [off] with check_relations: the look-around (12: a full turn)


class ValueMapConfig(_Section):
    # the per-cell Gaussian belief of how promising a place is for the goal, and how frontiers are scored by it
    prior_mean: float = 0.5  # [paper] mu0
    prior_variance: float = 0.5  # [paper] sigma0^2
    observation_variance: float = 0.1  # [paper] variance of one confidence observation at the cone centre
    ucb_beta: float = 1.7  # [paper] beta in UCB = mu + beta sigma
    score_radius_m: float = 0.5  # [paper] UCB is scored as the median within this radius of a point
    cone_falloff_power: float = 2.0  # [paper] confidence weight falls off as cos(angle from the optical axis)^p
    # [off] "prior": candidates' scores are divided by the prior's UCB (mu0 + beta sigma0), so small spreads stay
    # small, instead of "minmax" over the candidates (any spread, however small, becomes 0..1)
    score_normalisation: Literal["minmax", "prior"] = "minmax"
    # [off] "mean": a frontier is scored by the median posterior mean of the seen cells there (the prior where none),
    # not the paper's "ucb", whose bonus at the edge of the unseen mostly counts unseen cells
    score_statistic: Literal["ucb", "mean"] = "ucb"
    # [off] "detector": a step paints the goal score alone over its view cone (where the goal was seen), not the
    # paper's "gate", the max of it and the reasoner's gate (how goal-like the room in view looks)
    confidence: Literal["gate", "detector"] = "gate"


class FrontierConfig(_Section):
    max_candidates: int = 4  # [paper] K frontiers, by priority, that the utility chooses among
    # [off] the goalvlm policy's K candidates trade their last for the nearest reachable frontier when that is not
    # among them by priority (extract_frontiers always does; nearest-frontier sees every frontier)
    keep_nearest_candidate: bool = False
    min_size_cells: int = 10  # [on] smaller frontiers are dropped
    fill_pocket_max_cells: int = 20  # [on] unexplored pockets up to this size are filled first
    # [off] the distance field that ranks frontiers is marched on blocks of this many cells a side (1: on the map's
    # cells): a faster frontier extraction, with distances within a block; every trajectory changes
    distance_field_block_cells: int = Field(1, ge=1)


class PlanningConfig(_Section):
    agent_radius_m: float = 0.17  # [paper] the agent's body, obstacles are inflated by it
    forward_step_m: float = 0.25  # [paper] MOVE_FORWARD
    turn_deg: float = 30.0  # [paper] TURN_LEFT / TURN_RIGHT
    small_turn_deg: float = 10.0  # [on] the small turns (the _S actions)
    # [on] walk on while the short-term goal is within this bearing (the plan is redone every step, so the error
    # does not add up); a tight band spends most of the step budget on small turns
    forward_tolerance_deg: float = Field(15.0, ge=0.0)
    short_term_goal_cells: int = 25  # [on] clip, 1.25 m
    stop_radius_m: float = 0.7  # [on] STOP when this close to a confirmed goal (inside the 1.0 m success radius)
    stuck_stop_radius_m: float = 0.8  # [on] blocked this close to the goal: STOP rather than push
    # [on] until the agent has walked early_stop_path_m in the subtask it STOPs within early_stop_radius_m: near the
    # start every further step is a large share of a short path, which outweighs the wider radius's risk
    early_stop_radius_m: float = Field(0.9, ge=0.0)
    early_stop_path_m: float = Field(1.0, ge=0.0)
    collision_move_threshold_m: float = 0.05  # [on] a forward step that moves less than this collided
    max_stuck_steps: int = 12  # [on] stuck longer than this: the controller gives up and the waypoint is blacklisted
    plan_window_margin_cells: int = 40  # [on] the least margin of the planning window around agent and goal


class PolicyConfig(_Section):
    name: PolicyName = "goalvlm"  # goalvlm | nearest-frontier | random
    vlm_weight_complement: float = 0.35  # [paper] w in U = (1-w) s_vlm + w v_ucb
    replan_period_steps: int = 10  # [on] the frontier is chosen anew every this many steps
    use_reasoning: bool = True  # [paper] the reasoner scores the frontiers (off: the --no-reasoning ablation)
    use_memory: bool = True  # [paper] the object memory (off: the --no-memory ablation)
    # [on] prompted every step besides the goal: feeds the object memory, describes frontiers to the reasoner and
    # competes with the goal for a mask (goal.competitor_ratio). Household objects; shorten it for a slow detector
    landmark_vocabulary: list[str] = Field(
        default_factory=lambda: [
            "refrigerator", "stove", "oven", "microwave", "dishwasher", "kitchen sink", "kitchen counter",
            "bathroom sink", "toilet", "bathtub", "shower", "mirror", "towel", "washing machine",
            "bed", "nightstand", "dresser", "wardrobe", "sofa", "armchair", "chair", "office chair", "stool",
            "coffee table", "dining table", "side table", "desk", "bookshelf", "shelf", "cabinet",
            "tv", "tv stand", "computer monitor", "keyboard", "speaker", "lamp", "floor lamp", "ceiling light",
            "rug", "curtain", "cushion", "potted plant", "picture", "photo frame", "clock", "vase", "book",
            "trash can", "laundry basket", "box", "suitcase", "shoes", "radiator", "air conditioner", "fan",
            "mug", "bottle", "bowl", "cooking pot", "kettle", "car", "bicycle", "ladder", "toolbox",
        ]
    )
    # [off] > 1: the landmark vocabulary is asked on every k-th step only, and on any frame where the goal is
    # detected; the detector's cost is about linear in prompts, so this is for slow detectors only (1: every step)
    landmark_every_steps: int = Field(1, ge=1)
    memory_match_threshold: float = 0.80  # [on] the least similarity of a remembered label to the goal
    # [on] a description's remembered instances are ranked by the other labels it names seen within this radius
    # ("the lamp next to the bed": the lamp with a bed beside it)
    memory_relation_radius_m: float = Field(2.0, gt=0)
    # [on] remember each instance's colour (needs RGB); a description's instances its labels rank alike go by score
    # less this per L*a*b* unit (lightness halved) from the colour it names ("the yellow book", not the red); 0: off
    memory_colour_weight: float = Field(0.01, ge=0.0)
    # [on] remembered instances walked to per subtask, the next best after one is rejected up close or unreachable
    # (1: explore after the first); a wrong lead is the costliest start of a later subtask
    memory_max_leads: int = Field(3, ge=1)
    memory_arrival_radius_m: float = 1.0  # [on] at a remembered instance: look around for confirmation
    memory_look_steps: int = 12  # [on] a full turn of 30-degree steps; then the memory entry is rejected
    # [on] a description goal detected without its head noun points at what the object is on or next to: walk to
    # within this of it and look around (memory_look_steps); 0 turns it off
    inspect_radius_m: float = Field(1.0, ge=0.0)
    inspect_skip_radius_m: float = Field(1.5, gt=0.0)  # [on] places this close to an inspected one are skipped
    landmark_radius_m: float = 2.5  # [on] landmarks this close to a frontier describe it to the reasoner
    # [on] path-distance term blended into U (the paper has none): U' = (1-d) U + d (1 - dist/max dist)
    distance_weight: float = 0.6
    # [off] the distance term's weight near the start of a subtask, until the agent has walked start_distance_path_m
    # (None: distance_weight throughout): GOAT chains often put the next target near the last one
    start_distance_weight: float | None = Field(None, ge=0.0, le=1.0)
    start_distance_path_m: float = Field(3.0, ge=0.0)  # [off] with start_distance_weight
    # [off] the distance term's unit in metres, so a detour costs the same whatever else is on offer (None: the
    # farthest candidate's distance)
    distance_scale_m: float | None = Field(None, gt=0)
    switch_margin: float = 0.15  # [on] keep the current frontier unless another is this much better
    frontier_arrival_m: float = 0.5  # [on] a frontier waypoint this close is reached
    arrival_look_steps: int = 6  # [on] at a frontier waypoint that is still a frontier: turn this long, then skip it
    tall_obstacle_min_m: float = 1.0  # [on] obstacle points this high block a line of sight (the goal wall check)
    approach_stall_steps: int = 40  # [on] approaching a goal without getting 10 cm closer for this long: drop it
    # [off] a goal this agent dropped for a stalled approach within this distance of it (m; None: never) is not
    # confirmed again by its own detections in the subtask, so it does not push against the same obstacle again
    refuse_abandoned_within_m: float | None = Field(None, gt=0.0)
    close_range_m: float = 3.0  # [on] once the map has no frontier, cover the cells not yet seen from this close
    blacklist_radius_m: float = 0.75  # [on] skip frontiers whose waypoint is this close to a reached/abandoned one
    give_up_no_frontier_steps: int = 24  # [on] no frontier and no goal for this long: STOP
    # [on] turn on the spot at the start of every subtask (12 x 30 deg = a full turn): a target in view of where the
    # team stands is found before anyone moves, and turning costs steps, not path length
    start_scan_turns: int = Field(12, ge=0)
    # [on] small turns towards an unconfirmed detection of the goal before going on (0: off): a confirmation needs two
    # detections in a row, and a 30-degree turn moves most things out of the 42-degree view
    glance_turns: int = Field(1, ge=0)
    step_budget: int = 500  # [paper] GOAT-Bench's steps per subtask


class CoordinationConfig(_Section):
    allocation: Allocation = "greedy"  # [paper] greedy | optimal | none
    neighbour_radius_m: float = 1.5  # [on] frontiers this close to a taken one are removed too
    # [on] once the goal is confirmed only the agent nearest to it walks there (the team's path length counts each
    # step some agent moves); the others turn on the spot, which keeps them looking
    single_approacher: bool = True
    # [on] the same for a remembered instance: only the agent nearest to it walks there, the others look around on
    # the spot until it is confirmed or rejected (a rejection frees them at once)
    single_memory_approacher: bool = True


class _ModelServerSection(_Section):
    """What the two model servers share: request limits and the bearer token (the clients send it too)."""

    max_body_mb: float = 16.0
    max_concurrent_requests: int = Field(8, ge=1)  # inference requests in flight; more are answered 429
    body_timeout_s: float = Field(10.0, gt=0)  # a request body that takes longer to arrive is answered 408
    auth_token: SecretStr | None = None  # bearer token the server requires on /v1 and the clients send
    auth_token_file: str | None = None  # or the file holding it (``goalvlm certs init`` writes model-token)
    max_image_pixels: int = Field(2048 * 2048, ge=1, le=4096 * 4096)  # larger images are answered 413


class DetectorConfig(_ModelServerSection):
    backend: DetectorBackend = "sim"  # sim | sam3 | http
    url: str = "http://127.0.0.1:8101"
    checkpoint: str | None = None  # local folder of a transformers Sam3Model checkpoint
    batch_window_ms: float = 5.0
    max_batch: int = 8
    timeout_s: float = 2.0
    device: str = "auto"  # auto (cuda when present) | cpu | cuda | cuda:N
    seed: int = 0  # the sim backend's noise seed
    # the server (goalvlm serve detector)
    host: str = "127.0.0.1"
    port: int = 8101

    @field_validator("backend", mode="before")
    @classmethod
    def _not_an_oracle(cls, value: Any) -> Any:
        return refuse_oracle("detector", value, get_args(OracleDetector))


class ReasonerConfig(_ModelServerSection):
    backend: ReasonerBackend = "prior"  # prior | openai | transformers | http
    url: str = "http://127.0.0.1:8102"
    openai_base_url: str = "http://127.0.0.1:8000/v1"
    openai_model: str = "SpaceOM"
    checkpoint: str | None = None  # local Qwen2.5-VL-family folder
    timeout_s: float = 5.0
    device: str = "auto"
    prompt_version: str = "reasoner_v1"  # goalvlm/prompts/<version>.yaml
    chain_mode: ChainMode = "all"  # all (one model call for the four stages) | chain (one call per stage)
    openai_api_key: SecretStr | None = None  # never written to a run folder or a log
    # the server (goalvlm serve reasoner)
    host: str = "127.0.0.1"
    port: int = 8102

    @field_validator("backend", mode="before")
    @classmethod
    def _not_an_oracle(cls, value: Any) -> Any:
        return refuse_oracle("reasoner", value, get_args(OracleReasoner))


class SimConfig(_Section):
    num_agents: int = 2
    actuation_noise: bool = False
    seed: int = 0
    # rendered ray lengths rounded to this step (m; 0: off): Embree builds and CPUs differ in a hit's last bits, which
    # a GOAT chain turns into another run; a millimetre step, a depth sensor's, hides most of that (off by default)
    depth_quantum_m: float = Field(0.0, ge=0.0, le=0.05)


class BusConfig(_Section):
    mission: str = "default"
    mode: BusMode = "peer"  # peer (loopback, no multicast) | client (connect to zenohd)
    connect: list[str] = Field(default_factory=list)
    listen: list[str] = Field(default_factory=list)
    # mutual TLS (``goalvlm certs init``): the station CA, this process's certificate and key; all or none
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    # a folder of <service>-<i>.crt/.key (``goalvlm certs init``): an identical replica that claims its id
    # shows the certificate of the id it claims (with tls_ca, instead of tls_cert / tls_key)
    tls_identities: str | None = None

    @model_validator(mode="after")
    def _tls_all_or_none(self) -> BusConfig:
        given = [v is not None for v in (self.tls_ca, self.tls_cert, self.tls_key)]
        if self.tls_identities is not None:
            if self.tls_ca is None or self.tls_cert is not None or self.tls_key is not None:
                raise ValueError("bus.tls_identities goes with bus.tls_ca alone (the certificate is the claimed id's)")
            return self
        if any(given) and not all(given):
            raise ValueError("bus.tls_ca, bus.tls_cert and bus.tls_key go together: give all three or none")
        return self

    @property
    def tls(self) -> tuple[str, str, str] | None:
        return None if self.tls_ca is None else (self.tls_ca, self.tls_cert, self.tls_key)


class GatewayConfig(_Section):
    """One drone's gateway (``services/gateway``): MAVLink link, RGB-D source and safety envelope.
    Fence and heights are map-frame metres (the paper's lab: 10 x 5 m, altitude <= 2 m)."""

    agent_id: int = 0
    # pymavlink connection string (the listening interface is part of it); "none" = replay without a vehicle
    mavlink_url: str = "udpin:127.0.0.1:14550"
    mavlink_key_file: str | None = None  # MAVLink2 signing key (32 bytes, raw or hex): unsigned input is ignored
    mavlink_baud: int = 921600
    source_system: int = 255
    source_component: int = 190
    vehicle_system: int = Field(1, ge=1, le=255)  # the autopilot's MAVLink system id: nothing else is the vehicle
    vehicle_component: int = Field(1, ge=1, le=255)  # its component id (1: the autopilot)
    heartbeat_hz: float = 1.0
    stream_hz: float = 20.0  # LOCAL_POSITION_NED and ATTITUDE
    link_timeout_s: float = 3.0
    ned_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)  # NED of the map origin (on the floor)
    map_x_yaw_deg: float = 0.0  # NED yaw of the map +x axis
    fence_x: tuple[float, float] = (-5.0, 5.0)
    fence_y: tuple[float, float] = (-2.5, 2.5)
    max_altitude_m: float = 2.0
    flight_height_m: float = 1.2
    max_step_m: float = 0.5
    max_speed_mps: float = 0.5
    max_yaw_rate_deg_s: float = 45.0
    command_timeout_s: float = Field(8.0, gt=0)  # a move is answered within this
    takeoff_timeout_s: float = Field(15.0, gt=0)
    land_timeout_s: float = Field(30.0, gt=0)
    position_tolerance_m: float = 0.08
    yaw_tolerance_deg: float = 4.0
    watchdog_s: float = Field(5.0, gt=0)  # no command for this long while airborne: failsafe hold
    failsafe_land_s: float = Field(10.0, gt=0)  # a loss (planner, pose, link) that lasts this long: land
    fence_return_s: float = Field(5.0, gt=0)  # outside the fence this long (braking back inside): land
    pose_timeout_s: float = Field(0.5, gt=0)  # an autopilot pose older than this is stale
    ekf_grace_s: float = Field(1.0, ge=0)  # a bad EKF for this long while airborne: land
    battery_low_pct: float = Field(30.0, ge=0, le=100)  # below: takeoff refused
    battery_critical_pct: float = Field(15.0, ge=0, le=100)  # below while airborne: land
    arming_enabled: bool = False  # the arming interlock; also opened by an explicit enable_arming command
    # the operator's Ed25519 public key (PEM, ``goalvlm certs init``): enable_arming, arm and takeoff must carry
    # its signature; without it they are refused from the bus
    operator_public_key: str | None = None
    auto_takeoff: bool = False  # with arming enabled: GUIDED, arm and take off at start
    source: FrameSource = "recording"  # recording | realsense | none (no camera)
    recording_path: str | None = None
    recording_loop: bool = False
    frame_hz: float = 5.0
    pose_source: PoseSource = "vehicle"  # vehicle (autopilot pose at capture time) | recording
    camera_offset_m: float = 0.0  # camera above the vehicle's reference point
    camera_elevation_deg: float = 0.0
    mocap_forward: MocapForward = "none"  # none | vision_position_estimate | odometry (recorded poses -> autopilot)
    rgb_codec: RGBCodec = "zlib"  # zlib | png | jpeg


class ConsoleConfig(_Section):
    """The operator's console (``services/console``): tasks for the team, vehicle commands, the live view."""

    host: str = "127.0.0.1"  # bind address; the console can make drones fly: expose it only behind an auth proxy
    port: int = Field(8103, ge=1, le=65_535)  # HTTP port of the page, the API and the live view's WebSocket
    data_dir: str = "runs/console"  # folder of its task database (console.sqlite), kept across restarts
    operator_key: str | None = None  # the operator's Ed25519 private key (certs init): signs arm, takeoff, ...
    step_budget: int = Field(500, ge=1, le=100_000)  # steps per goal of a task that names no budget
    live_hz: float = Field(5.0, ge=1.0, le=30.0)  # live view: poses, modes and vehicles per second
    map_hz: float = Field(1.0, gt=0.0, le=10.0)  # live view: map and camera pictures per second
    command_wait_s: float = Field(45.0, gt=0.0, le=300.0)  # longest wait for a gateway's answer to one command


class GoalVLMConfig(BaseSettings):
    """The whole configuration. ``GoalVLMConfig.load(path)`` reads YAML then environment."""

    model_config = SettingsConfigDict(env_prefix="GOALVLM_", env_nested_delimiter="__", extra="forbid")

    camera: CameraConfig = Field(default_factory=CameraConfig)
    mapping: MappingConfig = Field(default_factory=MappingConfig)
    goal: GoalConfig = Field(default_factory=GoalConfig)
    value_map: ValueMapConfig = Field(default_factory=ValueMapConfig)
    frontiers: FrontierConfig = Field(default_factory=FrontierConfig)
    planning: PlanningConfig = Field(default_factory=PlanningConfig)
    policy: PolicyConfig = Field(default_factory=PolicyConfig)
    coordination: CoordinationConfig = Field(default_factory=CoordinationConfig)
    detector: DetectorConfig = Field(default_factory=DetectorConfig)
    reasoner: ReasonerConfig = Field(default_factory=ReasonerConfig)
    sim: SimConfig = Field(default_factory=SimConfig)
    bus: BusConfig = Field(default_factory=BusConfig)
    gateway: GatewayConfig = Field(default_factory=GatewayConfig)
    console: ConsoleConfig = Field(default_factory=ConsoleConfig)

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # called on every construction, before any source is read: nothing unknown is silently ignored
        init_kwargs = getattr(init_settings, "init_kwargs", None)
        if isinstance(init_kwargs, Mapping):
            check_config_keys(init_kwargs, "the arguments")
        check_config_environment()
        # environment overrides the file, which overrides the defaults
        return (env_settings, init_settings)

    @classmethod
    def load(cls, path: str | Path | None = None, **overrides: Any) -> GoalVLMConfig:
        """The file's settings (YAML), then ``overrides`` (section -> dict), then the environment.
        Raises ``UnknownConfigKey`` for a key or ``GOALVLM_`` variable that names no setting."""
        data: dict[str, Any] = {}
        if path is not None:
            text = Path(path).read_text()
            loaded = yaml.safe_load(text) or {}
            if not isinstance(loaded, dict):
                raise ValueError(f"config file {path} must hold a mapping, got {type(loaded).__name__}")
            check_config_keys(loaded, str(path))
            data = loaded
        check_config_keys(overrides, "the arguments of GoalVLMConfig.load")
        data.update(overrides)
        return cls(**data)

    @property
    def obstacle_band_m(self) -> tuple[float, float]:
        """Heights above the floor whose points count as obstacles: [25 cm, h_s + 50 cm]."""
        return (
            self.mapping.obstacle_min_height_m,
            self.camera.height_m + self.mapping.obstacle_height_margin_m,
        )

    @property
    def turn_rad(self) -> float:
        return math.radians(self.planning.turn_deg)


def config_sections() -> dict[str, list[str]]:
    """Section name -> its field names, as a file or ``GOALVLM_<SECTION>__<FIELD>`` spells them."""
    return {name: list(field.annotation.model_fields) for name, field in GoalVLMConfig.model_fields.items()}


def check_config_keys(data: Mapping[Any, Any], where: str) -> None:
    """Raise ``UnknownConfigKey`` when ``data`` (section -> mapping of fields, as in a YAML file) names a
    section or a field that does not exist, with the nearest valid key of each."""
    sections = config_sections()
    unknown: list[tuple[str, str | None]] = []
    for key, value in data.items():
        name = str(key)
        if name not in sections:
            unknown.append((name, nearest_name(name, sections)))
        elif isinstance(value, Mapping):
            for sub in value:
                if str(sub) not in sections[name]:
                    nearest = nearest_name(str(sub), sections[name])
                    unknown.append((f"{name}.{sub}", nearest and f"{name}.{nearest}"))
    if unknown:
        raise UnknownConfigKey(unknown_names_message("config key", unknown, where))


def config_env_names() -> list[str]:
    """Every ``GOALVLM_<SECTION>__<FIELD>`` variable this config reads."""
    return [f"{ENV_PREFIX}{section}__{name}".upper() for section, names in config_sections().items() for name in names]


def check_config_environment(environ: Mapping[str, str] | None = None) -> None:
    """Raise ``UnknownConfigKey`` for a ``GOALVLM_`` variable (any case, as pydantic-settings reads them)
    that is no field of this config, no ``GOALVLM_RUNTIME_`` setting and none of ``NOT_CONFIG_VARIABLES``,
    naming the nearest valid variable (of the config or of the runtime settings)."""
    environ = os.environ if environ is None else environ
    fields = config_env_names()
    valid = set(fields) | {f"{ENV_PREFIX}{section}".upper() for section in config_sections()} | NOT_CONFIG_VARIABLES
    unknown = [name for name in environ if name.upper().startswith(ENV_PREFIX)
               and not name.upper().startswith(RUNTIME_ENV_PREFIX) and name.upper() not in valid]
    if not unknown:
        return
    from goalvlm.runtime.settings import runtime_env_names

    candidates = fields + runtime_env_names()
    found = [(name, nearest_name(name.upper(), candidates)) for name in sorted(unknown)]
    raise UnknownConfigKey(unknown_names_message("config variable", found, "the environment"))


def secret(value: SecretStr | None) -> str | None:
    """The plain text of an optional secret setting, for the one place that sends it."""
    return None if value is None else value.get_secret_value()


def model_token(section: DetectorConfig | ReasonerConfig) -> str | None:
    """A model server's bearer token: ``auth_token``, else the first line of ``auth_token_file``."""
    if section.auth_token is not None or section.auth_token_file is None:
        return secret(section.auth_token)
    try:
        token = Path(section.auth_token_file).read_text().strip()
    except OSError as exc:
        raise ValueError(f"cannot read the model servers' token {section.auth_token_file}: {exc.strerror}") from None
    if not token or "\n" in token:
        raise ValueError(f"{section.auth_token_file} must hold one token on one line")
    return token
