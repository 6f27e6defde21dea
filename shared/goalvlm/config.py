"""One typed configuration for the whole system.

Every constant of the GoalVLM method is a named default here. A config is loaded
from an optional YAML file and then from the environment, which overrides the file.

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
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

# the names a config may give; the CLIs take their ``choices`` from these (``typing.get_args``)
PolicyName = Literal["goalvlm", "nearest-frontier", "random"]  # goalvlm.agent.POLICIES
Allocation = Literal["greedy", "optimal", "none"]  # goalvlm.coordination.allocate
DetectorBackend = Literal["sim", "sam3", "http"]  # goalvlm.backends.DETECTORS
ReasonerBackend = Literal["prior", "openai", "transformers", "http"]  # goalvlm.backends.REASONERS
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


class CameraConfig(_Section):
    """The RGB-D sensor and how its frames are processed (GOAT-Bench / paper defaults)."""

    sensor_width: int = 360  # W_s, portrait sensor
    sensor_height: int = 640  # H_s
    processed_width: int = 160  # W_p, frames are resized (non-uniformly) to this
    processed_height: int = 120  # H_p
    hfov_deg: float = 42.0
    height_m: float = 1.31  # h_s, camera height above the floor
    elevation_deg: float = 0.0  # camera pitch, positive looks up
    min_depth_m: float = 0.5
    max_depth_m: float = 5.0


class MappingConfig(_Section):
    resolution_m: float = 0.05  # 5 cm cells
    map_size_cells: int = 480  # 480 x 480 = 24 m x 24 m
    vision_range_m: float = 5.0
    obstacle_min_height_m: float = 0.25  # band bottom
    obstacle_height_margin_m: float = 0.50  # band top = camera height + margin
    obstacle_threshold: float = 1.0  # tau_obs: points per column in the band
    explored_threshold: float = 1.0
    floor_tolerance_m: float = 0.10  # points below this count as floor for the free-space mark
    num_semantic_channels: int = 0


class GoalConfig(_Section):
    detection_threshold: float = 0.30  # tau_det
    confirmations: int = 2  # N_confirm consecutive consistent detections
    same_place_radius_m: float = 0.75  # two detections "land in the same place"
    depth_percentile_low: float = 10.0  # inlier band of depths inside a mask
    depth_percentile_high: float = 60.0
    depth_inlier_margin_m: float = 0.30
    # a jump of more than this between consecutive sorted depths of a mask splits it into surfaces, and
    # only the surface holding the median depth is the object (None: no split). An occluder or a neighbour
    # in front that covers more than the low percentile's share of the mask would otherwise pull the goal's
    # nearest cell towards the agent, which then stops outside success range (train-0002: a trash can's
    # cells reached 0.4 m in front of it, STOP 1.2 m away). 0.2 on train 0-15: SR 0.784 -> 0.773, SPL 0.328
    # -> 0.347, paired first differing subtasks +1 / -2, SPL sum +0.43. With refuse_abandoned_within_m = 2 on
    # the first subtasks of train 32-127 (--max-subtasks 1, all paired): successes +2 / -5, SR 0.708 -> 0.677,
    # SPL 0.290 -> 0.290; two of the five losses are mirrors, whose depth is the reflected room: the split
    # keeps one reflected surface. Not the default
    depth_gap_m: float | None = Field(None, gt=0.0)
    # the mask is eroded by this many pixels before projection (boundary pixels belong to the neighbours);
    # masks whose core would keep fewer than max(min pixels, a quarter of the mask) are projected whole
    mask_erode_px: int = Field(2, ge=0)
    mask_core_min_pixels: int = Field(12, ge=1)
    # a confirmed goal's cells are those at least this many of its observations put it in (the best-supported
    # ones while none has that many; 1: every cell any observation put it in). The agent plans to and stops
    # at the nearest goal cell, and a mask that bled onto a neighbour in a single frame left cells up to a
    # metre in front of the object: the agent stopped 0.6 m from them and 1.1-1.6 m from the object (val 50:
    # a potted plant, a coffee table, a trash can; 2 or 3 turned three of four such stops into successes).
    # 2 against 1, train 0-15 chains: goalvlm SR 0.794 -> 0.804, SPL 0.398 -> 0.396 (paired first differing
    # subtasks +2 / -0 successes, SPL sum +1.05); nearest frontier 0.835 -> 0.845, 0.422 -> 0.407 (+0 / -0,
    # -0.18). 3: goalvlm 0.784 / 0.372 (+1 / -0, +0.43)
    cell_min_support: int = Field(2, ge=1)
    wall_check: bool = True  # reject goal points seen through a mapped wall (mirrors, glass)
    floor_height_m: float = 0.05  # goal-mask points below this are floor bleeding, not the object
    wall_check_margin_m: float = 0.3  # a blocking wall must lie at least this far in front of the point
    # the goal's wall check ignores tall cells within an agent body of where any agent has stood: nothing
    # static is there, so they are a teammate's body mapped when it stood there (train 0-15 / 16-31 paired,
    # first differing subtasks: successes +3 / -1 and +0 / -0, SPL +0.55 and +1.57)
    wall_check_skips_trails: bool = True
    # the goal's wall check counts only obstacles a ray passes through and comes out of: rays grazing the wall
    # a mirror hangs on run through wall cells up to it (train 0-15 paired against a79f1de: 2 subtasks,
    # successes +1 / -0, SPL +0.02; train 16-31, with a79f1de's change, against f806e46: 12, +2 / -0, +0.93)
    wall_check_crossed_only: bool = True
    success_radius_m: float = 1.0
    # a description goal ("the small grey rug next to the bed") is also prompted by its head noun ("rug"): a
    # goal detection counts only where the head noun is detected on the same mask and the description
    # scores at least this fraction of it -- the other rugs score visibly lower for the description
    verify_descriptions: bool = True
    description_score_ratio: float = Field(0.97, gt=0, le=1)
    description_mask_iou: float = Field(0.5, gt=0, le=1)  # the least mask overlap (mask_overlap) of one object
    # how two prompts' masks are judged to cover one object (the head noun check, a competitor's mask, one
    # memory label per object): "iou", or "smaller" (the intersection over the smaller mask). Masks of one
    # object from two prompts differ at the boundary by a pixel or two; for a small object (a book of 60-100
    # px) one eroded and one dilated mask have an IoU of 0.3-0.4, so its head noun "was not detected" on it
    # (val-0034: the red book refused up close while the agent walked on). "smaller" against "iou", train 0-15
    # chains (goalvlm SR 0.794, SPL 0.398): SR 0.753, SPL 0.362 (first differing subtasks +1 / -1, SPL sum
    # +0.41): a looser match lets more wrong masks through too; not the default
    mask_overlap: Literal["iou", "smaller"] = "iou"
    # open-vocabulary classification: a goal detection is dropped when another landmark prompt (neither a
    # broader nor a narrower name of the goal) scores the same mask so much higher that score x ratio still
    # beats the goal's -- the kitchen sink seen when asked for a bathroom sink
    reject_competitors: bool = True
    competitor_ratio: float = Field(0.9, gt=0, le=1)
    # a compound object name ("glass door"; a description's head noun too) is also prompted by its broader name,
    # its last word ("door"); a goal detection is dropped where the broader name scores the same mask so much
    # higher that its score x competitor_ratio beats the goal's: a plain door is a fair "glass door" to a
    # text-prompted detector but a far better "door", while a glass door is the better "glass door". Against
    # 736e495 (off): train 0-31 chains N=1 SR 0.732 -> 0.742, SPL 0.410 -> 0.415; N=2 0.799 -> 0.794, 0.375 ->
    # 0.371 (few compound goals there); val 50-99 replays of the three N=1 "glass door" STOPs at a plain door:
    # two now STOP at the glass door (val-0078, val-0062), one (val-0068) still at a door
    reject_broader_name: bool = True
    # a description's relations name landmarks ("the white air conditioner above the desk"): standing at a
    # confirmed description goal, the agent refuses it (and explores on) when the team memory holds none of
    # the named landmarks of the vocabulary within relation_radius_m of it (needs the memory) after turning
    # on the spot relation_look_turns times to look for them (12: a full turn). On, train 0-31 N=1 (first 21
    # episodes): 2 refusals, one right (a STOP elsewhere became a budget run), one wrong (the anchor's memory
    # entry had been rejected as a lead before); SR 0.772 -> 0.763 on the first 19. Without the look-around it
    # refused three true targets whose landmark was behind the agent
    check_relations: bool = False
    relation_radius_m: float = Field(2.5, gt=0)
    relation_look_turns: int = Field(12, ge=0)


class ValueMapConfig(_Section):
    prior_mean: float = 0.5  # mu0
    prior_variance: float = 0.5  # sigma0^2
    observation_variance: float = 0.1  # variance of one confidence observation at the cone centre
    ucb_beta: float = 1.7
    score_radius_m: float = 0.5  # UCB is scored as the median within this radius of a point
    cone_falloff_power: float = 2.0  # confidence weight falls off as cos(angle from the optical axis)^p
    # how candidates' UCB scores are put on [0, 1]: "minmax" over the candidates (any spread, however small,
    # becomes 0..1) or "prior" (divided by the prior's UCB mu0 + beta sigma0, so small spreads stay small).
    # "prior" against "minmax", train 0-15 / 16-31: SR 0.784 -> 0.804 / 0.773 -> 0.711, SPL 0.328 -> 0.348 /
    # 0.330 -> 0.282 (paired first differing subtasks +3/-1, SPL sum +0.03 / +2/-2, +0.57): no gain that holds
    score_normalisation: Literal["minmax", "prior"] = "minmax"
    # what a frontier is scored by: "ucb" (the paper: mu + beta sigma, median within score_radius_m) or "mean"
    # (the median posterior mean of the cells there the team has seen, the prior mean where none: how goal-like
    # the place the frontier opens from looked). A frontier is the edge of the unseen by definition, so the UCB
    # bonus there mostly counts how many of the disc's cells are still unseen; "mean" keeps only what was seen.
    # "mean" against "ucb", train 32-127 first subtasks (96, N=2): SR 0.708 -> 0.771, SPL 0.290 -> 0.308 (first
    # differing subtasks +10/-4, SPL sum +1.77; against nearest frontier +8/-8, +0.75) -- the first utility
    # change that matches distance alone there; whole chains, train 0-15: SR 0.784 -> 0.825, SPL 0.328 -> 0.378
    # (SPL +0.051 [-0.005, +0.113]), 16-31: 0.773 -> 0.732, 0.330 -> 0.320; val 50 (reported, not tuned on):
    # SR 0.766 -> 0.742, SPL 0.301 -> 0.294 (whole chains SPL -0.008 [-0.034, +0.018]; first differing
    # subtasks +5/-5, SPL sum -1.42): not the default
    score_statistic: Literal["ucb", "mean"] = "ucb"
    # what a step paints over its view cone (c_t): "gate" (the paper: max of the detector's goal score and the
    # reasoner's gate, i.e. how goal-like the room in view looks) or "detector" (the goal score alone: where
    # the goal was seen, not where it might be -- the reasoner still ranks frontiers). "detector" against
    # "gate", train 0-15 / 16-31 chains: SR 0.784 -> 0.804 / 0.773 -> 0.742, SPL 0.328 -> 0.349 / 0.330 -> 0.333
    # (0-31: 0.778 / 0.329 -> 0.773 / 0.341; nearest frontier 0.778 / 0.350, paired SPL -0.009 [-0.049, +0.034]);
    # val 50 (reported, not tuned on): SR 0.766 -> 0.756, SPL 0.301 -> 0.301: not the default
    confidence: Literal["gate", "detector"] = "gate"


class FrontierConfig(_Section):
    # K. 0 (every frontier) against 4, train 32-127 first subtasks (96, N=2): SR 0.708 -> 0.688, SPL 0.290 ->
    # 0.279 (first differing subtasks +9/-11, SPL sum -1.01); nearest frontier over every frontier is at 0.771 /
    # 0.300 there: the more the utility chooses among, the further it falls behind distance alone
    max_candidates: int = 4
    # whether the goalvlm policy's K candidates trade their last for the nearest reachable frontier when that
    # is not among the K by priority (extract_frontiers always does; nearest-frontier sees every frontier).
    # True against False, train 32-127 first subtasks (96, N=2): SR 0.708 -> 0.698, SPL 0.290 -> 0.280,
    # first divergences (46) +5/-6 successes, SPL sum -0.90; whole chains, train 0-31 (194 subtasks): SR 0.778
    # -> 0.742, SPL 0.329 -> 0.299: not the default
    keep_nearest_candidate: bool = False
    min_size_cells: int = 10
    fill_pocket_max_cells: int = 20  # unexplored pockets up to this size are filled first
    # the agent's distance field that ranks frontiers is marched on blocks of this many cells a side (1: on
    # the map's cells). Frontiers are re-extracted whenever the one an agent heads to gets explored (~0.6 per
    # team step), and the march is most of that; 2 halves an extraction, distances within a block. The
    # whole loop gained only 4 % agent steps/s (val-0004, alternated: 35.8 vs 34.6) and every trajectory
    # changes: not the default
    distance_field_block_cells: int = Field(1, ge=1)


class PlanningConfig(_Section):
    agent_radius_m: float = 0.17
    forward_step_m: float = 0.25
    turn_deg: float = 30.0
    small_turn_deg: float = 10.0
    # walk on while the short-term goal is within this bearing (the plan is redone every step, so the error
    # does not add up); a tight band spends most of the step budget on 10-degree turns (train 0-15: 5 deg was
    # part of SR 0.711 / SPL 0.270, 15 deg of 0.794 / 0.356; 25 deg on top of that gave 0.711 / 0.300)
    forward_tolerance_deg: float = Field(15.0, ge=0.0)
    short_term_goal_cells: int = 25  # clip, 1.25 m
    # STOP when this close to a confirmed goal (inside the 1.0 m success radius); train 0-15 with 0.85 / 0.9:
    # SR 0.794 -> 0.732, SPL 0.356 -> 0.322. With goal.cell_min_support = 2 (fewer stray goal cells), 0.8 against
    # 0.7: SR 0.804 -> 0.773, SPL 0.396 -> 0.404 (first differing subtasks +2 / -1, SPL sum +0.75): noise-sized
    stop_radius_m: float = 0.7
    stuck_stop_radius_m: float = 0.8  # blocked this close to the goal: STOP rather than push
    # until the agent has walked early_stop_path_m in the subtask it STOPs within early_stop_radius_m: a target
    # found from (next to) the start makes every further step a large share of a short path, so SPL gains
    # more than the wider radius risks (0.7 -> 0.9: train 0-15 SR 0.794 -> 0.825, SPL 0.356 -> 0.366; train
    # 16-31 0.773 -> 0.763, 0.262 -> 0.280; on the subtasks starting within 1 m of the success region SPL
    # 0.248 -> 0.316 and 0.124 -> 0.223; val 0.247 -> 0.253)
    early_stop_radius_m: float = Field(0.9, ge=0.0)
    early_stop_path_m: float = Field(1.0, ge=0.0)
    collision_move_threshold_m: float = 0.05
    max_stuck_steps: int = 12
    plan_window_margin_cells: int = 40


class PolicyConfig(_Section):
    name: PolicyName = "goalvlm"  # goalvlm | nearest-frontier | random
    # w in U = (1-w) s_vlm + w v_ucb. 0.15 against 0.35, train 0-15 / 16-31: SR 0.784 -> 0.814 / 0.773 -> 0.711,
    # SPL 0.328 -> 0.326 / 0.330 -> 0.289: no gain that holds. 0 (no value map in U), train 0-31 chains: SR 0.778
    # -> 0.753, SPL 0.329 -> 0.328, although per choice the UCB points away from the goal (docs/results.md)
    vlm_weight_complement: float = 0.35
    replan_period_steps: int = 10
    use_reasoning: bool = True
    use_memory: bool = True
    # prompted every step besides the goal: what is seen goes into the object memory (a later target may
    # be one of them), describes frontiers to the reasoner, and competes with the goal for a mask (see
    # GoalConfig.competitor_ratio). Common household objects; shorten it for a slow detector.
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
    # the landmark vocabulary is asked on every k-th step only (1: every step), and on any frame where the goal
    # is detected (its competitors must be checked there): the detector's cost is ~linear in prompts; steps
    # without landmarks keep the last step's visible labels for the reasoner and add nothing to the memory.
    # 2 against 1, train 0-15: SR 0.784 -> 0.722, SPL 0.328 -> 0.313 (paired first differing subtasks +0/-4,
    # SPL sum -0.66) for +2.5 % agent steps/s with the sim detector: for slow detectors only
    landmark_every_steps: int = Field(1, ge=1)
    memory_match_threshold: float = 0.80
    # a description's remembered instances are ranked by the other labels it names seen within this radius
    # ("the lamp next to the bed": the lamp with a bed beside it)
    memory_relation_radius_m: float = Field(2.0, gt=0)
    # > 0: remember the colour each instance's masks show (needs RGB; goalvlm.appearance), and rank the
    # remembered instances of a description's head noun that the named labels rank alike by their detection
    # score less this much per unit of distance (L*a*b*, lightness halved) between their colour and the one
    # the description names ("the yellow book": not the red one; unrelated colours are ~50 apart). 0: off.
    # Lead choices of train 0-31 (80 with several candidates; docs/results.md): the first one is at the
    # target 43 times by score, 40 with the colour before the score, 48-51 with weights 0.004-0.015. 0.01
    # against off, train 0-15 chains: SR 0.835 -> 0.845, SPL 0.415 -> 0.431 (whole chains SPL +0.017
    # [+0.006, +0.030]; first differing subtasks +2 / -0, +1.41); val 0-49 0.749 -> 0.756, 0.313 -> 0.318
    # (+0.005 [-0.008, +0.018]; first differing +4 / -0). Renders the colour image: ~5 % agent steps/s. The
    # default since 2026-12-21
    memory_colour_weight: float = Field(0.01, ge=0.0)
    # remembered instances walked to per subtask: after one is rejected up close (or found unreachable), walk
    # to the next best one not yet dropped, up to this many in all (1: explore after the first; a wrong lead
    # is the costliest start of a later subtask, SPL 0.03-0.18 against ~0.5 with a right one,
    # docs/results.md). 3 against 1, train 0-15 chains: goalvlm SR 0.773 -> 0.794, SPL 0.353 -> 0.398
    # (paired whole chains SPL +0.045 [+0.006, +0.083]); nearest frontier SR 0.794 -> 0.835, SPL 0.409 -> 0.422
    memory_max_leads: int = Field(3, ge=1)
    memory_arrival_radius_m: float = 1.0  # at a remembered instance: look around for confirmation
    memory_look_steps: int = 12  # a full turn of 30-degree steps; then the memory entry is rejected
    # a description goal detected without its head noun points at what the object is on or next to: walk up
    # to within inspect_radius_m of it and look around (memory_look_steps); places within inspect_skip_radius_m
    # of one already inspected are not inspected again; 0 turns it off (train 0-15: 1.0 m gave SPL 0.356,
    # 1.5 m -- where a 0.45 m table top is in view -- 0.338 at the same SR)
    inspect_radius_m: float = Field(1.0, ge=0.0)
    inspect_skip_radius_m: float = Field(1.5, gt=0.0)
    landmark_radius_m: float = 2.5  # landmarks this close to a frontier describe it to the reasoner
    # path-distance term blended into U (not in the paper, which has none): U' = (1-d) U + d (1 - dist/max dist)
    # train-8: 0.3 -> SR 0.689 / SPL 0.240, 0.6 -> 0.756 / 0.320, 0.8 -> 0.778 / 0.236. 0.8 against 0.6 on train
    # 32-127 first subtasks (96, N=2): SR 0.708 -> 0.781, SPL 0.290 -> 0.310 (+11/-4 successes, SPL sum +1.96),
    # but whole chains got worse, train 0-15 / 16-31: SR 0.784 -> 0.742 / 0.773 -> 0.742, SPL 0.328 -> 0.307 /
    # 0.330 -> 0.290 (first differing subtasks +1/-2, -0.52 / +4/-2, +0.76): not adopted
    distance_weight: float = 0.6
    # near the start of a subtask the distance term weighs this much instead (None: distance_weight
    # throughout), until the agent has walked start_distance_path_m in the subtask. GOAT chains put a third
    # of the targets within 2 m (geodesic) of where the previous one was found; when the start scan does not
    # see one (behind furniture, round a corner), the near frontiers hold it, and an early walk to a far,
    # semantically better frontier costs a large share of a short path (val 50: GoalVLM SPL 0.306 against
    # nearest frontier's 0.359 on those subtasks, 0.346 against 0.298 on goals 5 m and farther). 0.9 for the
    # first 3 m against off, train 0-15 chains (goalvlm SR 0.804, SPL 0.396): SR 0.753, SPL 0.409 (first
    # differing subtasks +0 / -2, SPL sum -0.86): not the default
    start_distance_weight: float | None = Field(None, ge=0.0, le=1.0)
    start_distance_path_m: float = Field(3.0, ge=0.0)
    # the distance term's unit: None divides by the farthest candidate's distance, a number (m) by itself
    # (a detour then costs the same whatever else is on offer). 5 m against None -- train 0-15 / 16-31: SPL
    # 0.328 -> 0.367 / 0.330 -> 0.328, SR 0.784 -> 0.784 / 0.773 -> 0.753, paired first differing subtasks
    # +2/-2 successes, SPL sum +0.33 / +3/-3, +0.43; val 50 (reported, not tuned on): SR 0.766 -> 0.749,
    # SPL 0.301 -> 0.301. Not the default: no gain that holds, and every ablation was measured with None.
    distance_scale_m: float | None = Field(None, gt=0)
    switch_margin: float = 0.15  # keep the current frontier unless another is this much better
    frontier_arrival_m: float = 0.5
    arrival_look_steps: int = 6  # at a frontier waypoint that is still a frontier: turn this long, then skip it
    tall_obstacle_min_m: float = 1.0  # obstacle points this high block a line of sight (the goal wall check)
    approach_stall_steps: int = 40  # approaching a goal without getting 10 cm closer for this long: drop it
    # a goal this agent dropped for a stalled approach within this distance of it (m; None: never) is not
    # confirmed again by its own detections in the subtask: the next sighting re-confirmed it at once, the
    # agent pushed against the same unmapped obstacle next to it until the budget ran out, and a teammate
    # holding the same goal waited, as the agent was nearer (train-0014). Dropped from afar (a detour the
    # plan found late), the goal is approached again when seen again: refusing every dropped goal lost
    # train-0000's first subtask. 2.0 with goal.depth_gap_m = 0.2 and frontiers.distance_field_block_cells = 2,
    # train 0-15 / 16-31: SR 0.784 -> 0.784 / 0.773 -> 0.763, SPL 0.328 -> 0.381 / 0.330 -> 0.287, paired
    # first differing subtasks +2 / -2, SPL sum -0.33 / +2 / -2, +0.20; with goal.depth_gap_m only, on the
    # first subtasks of train 32-127: +2 / -5 (see there). Not the default
    refuse_abandoned_within_m: float | None = Field(None, gt=0.0)
    close_range_m: float = 3.0  # once the map has no frontier, cover the cells not yet seen from this close
    blacklist_radius_m: float = 0.75  # frontiers whose waypoint is this close to a reached/abandoned one are skipped
    give_up_no_frontier_steps: int = 24  # no frontier and no goal for this long: STOP
    # turn on the spot at the start of every subtask (12 x 30 deg = a full turn): a target in view of where
    # the team stands is found before anyone moves, and turning costs steps, not path length (SPL)
    start_scan_turns: int = Field(12, ge=0)
    # small turns towards an unconfirmed detection of the goal before going on (0 turns it off): a confirmation
    # needs two detections in a row, and a 30-degree turn moves most things out of the 42-degree view (train
    # 0-15 / 16-31 paired, first differing subtasks: successes +0 / -1 and +2 / -1, SPL +1.28 and +0.08)
    glance_turns: int = Field(1, ge=0)
    step_budget: int = 500


class CoordinationConfig(_Section):
    allocation: Allocation = "greedy"  # greedy | optimal | none
    neighbour_radius_m: float = 1.5  # frontiers this close to a taken one are removed too
    # once the goal is confirmed only the agent nearest to it walks there (the team's path length counts
    # each step some agent moves); the others turn on the spot, which keeps them looking
    single_approacher: bool = True
    # the same for a remembered instance (GOAT chains: most later targets were seen on an earlier subtask, and
    # every agent is handed the same best-matching memory entry): only the agent nearest to it walks there,
    # the others look around on the spot until it is confirmed or rejected (a rejection frees them at once).
    # Off, the teammate's walk towards the same place costs the team path whenever the lead agent turns.
    # Against off, train 0-15 / 16-31 chains: goalvlm SR 0.784 -> 0.773 / 0.773 -> 0.794, SPL 0.328 -> 0.353 /
    # 0.330 -> 0.357; nearest frontier 0.814 -> 0.794, 0.385 -> 0.409 on 0-15
    single_memory_approacher: bool = True


class DetectorConfig(_Section):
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
    max_body_mb: float = 16.0


class ReasonerConfig(_Section):
    backend: ReasonerBackend = "prior"  # prior | openai | transformers | http
    url: str = "http://127.0.0.1:8102"
    openai_base_url: str = "http://127.0.0.1:8000/v1"
    openai_model: str = "SpaceOM"
    checkpoint: str | None = None  # local Qwen2.5-VL-family folder
    timeout_s: float = 5.0
    device: str = "auto"
    prompt_version: str = "reasoner_v1"  # goalvlm/prompts/<version>.yaml
    chain_mode: ChainMode = "all"  # all (one model call for the four stages) | chain (one call per stage)
    openai_api_key: str | None = None
    # the server (goalvlm serve reasoner)
    host: str = "127.0.0.1"
    port: int = 8102
    max_body_mb: float = 16.0


class SimConfig(_Section):
    num_agents: int = 2
    actuation_noise: bool = False
    seed: int = 0
    # Rendered ray lengths rounded to this step (metres; 0: Embree's float32 as it comes). Embree builds and
    # CPUs differ in a hit's last bits (Embree 2 against 4: a quarter of a frame's pixels, by < 3e-6 m),
    # and a GOAT chain turns that into another run; a millimetre step, a Kinect's, hides most of it.
    depth_quantum_m: float = Field(0.0, ge=0.0, le=0.05)


class BusConfig(_Section):
    mission: str = "default"
    mode: BusMode = "peer"  # peer (loopback, no multicast) | client (connect to zenohd)
    connect: list[str] = Field(default_factory=list)
    listen: list[str] = Field(default_factory=list)


class GatewayConfig(_Section):
    """One drone's gateway (``services/gateway``): MAVLink link, RGB-D source and safety envelope.
    Fence and heights are map-frame metres (the paper's lab: 10 x 5 m, altitude <= 2 m)."""

    agent_id: int = 0
    mavlink_url: str = "udpin:0.0.0.0:14550"  # pymavlink connection string; "none" = replay without a vehicle
    mavlink_baud: int = 921600
    source_system: int = 255
    source_component: int = 190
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
    command_timeout_s: float = 8.0
    position_tolerance_m: float = 0.08
    yaw_tolerance_deg: float = 4.0
    watchdog_s: float = 5.0  # no command for this long while flying: hold
    arming_enabled: bool = False  # the arming interlock; also opened by an explicit enable_arming command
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
