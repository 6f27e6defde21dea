"""GOAT-Bench / GoalVLM episode metrics: success, SPL, distance-to-goal and the paper's breakdowns.

Definitions (the paper and GOAT-Bench; every one is also a one-line string in ``METRIC_DEFINITIONS``):

* a **subtask** succeeds when the team issues STOP with an agent within ``1.0 m`` (Euclidean, in the
  floor plane) of the nearest surface point of a valid instance of the target, inside the per-subtask
  budget of ``500`` steps;
* **SPL** of a subtask is ``S * l / max(l, p)``: ``l`` the geodesic distance from the start to the nearest
  success region, ``p`` the path length actually travelled;
* for **N agents** the path length accumulates, step by step, the *maximum* displacement across agents
  (the team pays for its slowest-to-finish member, not for the sum), and the **DTG** (distance to goal at
  termination: geodesic distance to the success region) is the *minimum* across agents.

Geodesic distances come from the simulator's navigable grid; this module only does the arithmetic, so it
is shared by the in-process evaluator, the mission service and the reports. Summary statistics are
micro-averages over subtasks (as GOAT-Bench reports them); confidence intervals resample whole episodes,
because subtasks of one episode share a house and a start and are not independent.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

SUCCESS_RADIUS_M = 1.0
STEP_BUDGET = 500

# subtask end reasons
STOP_CALLED = "stop"  # an agent issued STOP (success is judged at that moment)
BUDGET_EXHAUSTED = "budget"  # the 500-step budget ran out without a STOP
STOP_REASONS = (STOP_CALLED, BUDGET_EXHAUSTED, "error")

# failure breakdown by DTG (the paper's bands), upper edges exclusive except the last
DTG_BANDS: tuple[tuple[str, float, float], ...] = (
    ("<1.5m", 0.0, 1.5),
    ("1.5-3m", 1.5, 3.0),
    (">3m", 3.0, math.inf),
)

EPISODE_PERFECT = "perfect"
EPISODE_PARTIAL = "partial"
EPISODE_FAILURE = "failure"

METRIC_DEFINITIONS: dict[str, str] = {
    "SR": "success rate: fraction of subtasks ended by STOP within 1.0 m (Euclidean, floor plane) of the nearest "
          "surface point of a valid target instance, inside the 500-step budget",
    "SPL": "success weighted by path length, mean over subtasks of S * l / max(l, p); l = geodesic start distance "
           "to the nearest success region, p = team path length (sum over steps of the max displacement across agents)",
    "DTG": "distance to goal at termination, mean over subtasks of the geodesic distance (m) to the nearest success "
           "region, minimum across agents; non-finite (unreachable) values are excluded and counted in "
           "DTG_unreachable (null when every subtask is unreachable)",
    "DTG_failures": "mean DTG (m) over failed subtasks only",
    "path_length": "mean team path length (m) per subtask: sum over steps of the maximum per-step displacement "
                   "across agents",
    "path_overhead": "sum of team path lengths over the sum of the longest single-agent path of each subtask: "
                     "1.0 when teammates walk in the same steps; above 1 what the N-agent path rule (max "
                     "displacement per step) charges for agents walking at different times (null without data)",
    "steps": "mean number of team steps per subtask (budget 500)",
    "SR_ci95": "95 % bootstrap confidence interval of SR (percentile method, episodes resampled with replacement)",
    "SPL_ci95": "95 % bootstrap confidence interval of SPL (percentile method, episodes resampled with replacement)",
    "episode_success": "fraction of episodes whose every subtask succeeded (same as the 'perfect' category)",
    "per_category": "SR, SPL and count per target category (object and description subtasks of that category)",
    "per_kind": "SR, SPL and count per subtask kind (object category vs language description)",
    "by_position": "SR, SPL and count by the subtask's position in its episode's chain (0 = first)",
    "episode_categories": "episodes by outcome: perfect (all subtasks succeeded), partial (some), "
                          "failure (none); counts and fractions of episodes",
    "failure_dtg_bands": "failed subtasks by DTG at termination: <1.5 m, 1.5-3 m, >3 m (unreachable counts as >3 m); "
                         "counts and fractions of failures",
    "stop_reasons": "count of subtasks per end reason: stop (STOP issued), budget (500 steps used), error",
}


def step_displacements(positions: np.ndarray) -> np.ndarray:
    """``(T, N)``: how far each agent moved in each step.

    ``positions`` is ``(T+1, N, 2)`` world ``(x, y)`` of every agent before and after each of ``T`` steps;
    ``(T+1, 2)`` is accepted for one agent. Turning in place or STOP moves nobody.
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim == 2:
        p = p[:, None, :]
    if p.ndim != 3 or p.shape[-1] < 2:
        raise ValueError(f"positions must be (T+1, N, 2) or (T+1, 2), got shape {np.shape(positions)}")
    if p.shape[1] == 0:
        raise ValueError("positions hold no agent")
    if not np.all(np.isfinite(p[..., :2])):
        raise ValueError("positions contain NaN or infinite values")
    return np.linalg.norm(np.diff(p[..., :2], axis=0), axis=-1)


def team_path_length(positions: np.ndarray) -> float:
    """Path length of a team: the sum over steps of the largest displacement of any agent in that step
    (``positions`` as for ``step_displacements``)."""
    step = step_displacements(positions)
    return float(step.max(axis=1).sum()) if step.size else 0.0


def team_dtg(per_agent_dtg: Sequence[float] | np.ndarray) -> float:
    """Distance to goal of the team: the minimum across agents (``inf`` when no agent can reach the goal)."""
    d = np.asarray(per_agent_dtg, dtype=np.float64).ravel()
    if d.size == 0:
        raise ValueError("no agent distance given")
    if np.any(np.isnan(d)) or np.any(d < 0):
        raise ValueError(f"distances must be non-negative numbers, got {d.tolist()}")
    return float(d.min())


def subtask_spl(success: bool, geodesic_start: float, path_length: float) -> float:
    """``S * l / max(l, p)``. A success that started inside the success region (``l = p = 0``) scores 1."""
    if not (geodesic_start >= 0 and math.isfinite(geodesic_start)):
        raise ValueError(f"geodesic start distance must be finite and >= 0, got {geodesic_start}")
    if not (path_length >= 0 and math.isfinite(path_length)):
        raise ValueError(f"path length must be finite and >= 0, got {path_length}")
    if not success:
        return 0.0
    denominator = max(geodesic_start, path_length)
    if denominator == 0.0:
        return 1.0
    return float(geodesic_start / denominator)


def distances_to_instances(stop_xy: np.ndarray, surface_points_list: Sequence[np.ndarray]) -> np.ndarray:
    """Euclidean floor-plane distance from each stop position to the nearest surface point of each instance.

    ``stop_xy`` is ``(2,)`` or ``(K, 2)`` (several agents); each element of ``surface_points_list`` is an
    ``(M, 2)`` or ``(M, 3)`` array of one instance's surface points (only ``x, y`` are used, so a picture
    hanging 1.5 m up counts by its footprint on the floor). Returns ``(K, len(surface_points_list))``.
    """
    stops = np.atleast_2d(np.asarray(stop_xy, dtype=np.float64))
    if stops.ndim != 2 or stops.shape[1] < 2 or not np.all(np.isfinite(stops[:, :2])):
        raise ValueError(f"stop_xy must be finite (2,) or (K, 2), got {np.shape(stop_xy)}")
    out = np.full((stops.shape[0], len(surface_points_list)), np.inf)
    for j, pts in enumerate(surface_points_list):
        pts = np.asarray(pts, dtype=np.float64)
        if pts.size == 0:
            continue  # an instance with no surface cannot be reached
        if pts.ndim != 2 or pts.shape[1] < 2:
            raise ValueError(f"surface points of instance {j} must be (M, 2) or (M, 3), got {pts.shape}")
        diff = stops[:, None, :2] - pts[None, :, :2]
        out[:, j] = np.sqrt(np.einsum("kmd,kmd->km", diff, diff).min(axis=1))
    return out


def success_from_stop(
    stop_xy: np.ndarray, surface_points_list: Sequence[np.ndarray], radius: float = SUCCESS_RADIUS_M
) -> bool:
    """Did a STOP at ``stop_xy`` (one agent ``(2,)`` or several ``(K, 2)``) land within ``radius`` of any
    valid instance? ``surface_points_list`` holds the surface points of every valid instance."""
    if not radius > 0:
        raise ValueError(f"success radius must be positive, got {radius}")
    if len(surface_points_list) == 0:
        return False
    return bool(np.any(distances_to_instances(stop_xy, surface_points_list) <= radius))


@dataclass
class SubtaskResult:
    """The outcome of one subtask of one episode (one row of ``subtasks.csv``)."""

    episode_id: str
    position: int  # index of the subtask in the episode's chain, 0 = first
    category: str  # target object category (also for description subtasks)
    kind: str  # "object" (any instance of the category) or "description" (one instance)
    success: bool
    spl: float
    dtg: float  # team DTG at termination (m); inf when unreachable
    geodesic_start: float  # l: geodesic start distance to the nearest success region (m)
    path_length: float  # p: team path length (m)
    steps: int  # team steps used (each step every agent acts once)
    stop_reason: str  # one of STOP_REASONS
    goal_text: str = ""  # the category name or the description given to the agents
    num_agents: int = 1
    matched_instance: int | None = None  # instance the successful STOP was judged against
    extra: dict[str, Any] = field(default_factory=dict)  # free-form (e.g. memory used, detector calls)
    agent_paths: list[float] = field(default_factory=list)  # each agent's own path length (m)

    def __post_init__(self) -> None:
        if self.position < 0:
            raise ValueError(f"subtask position must be >= 0, got {self.position}")
        if self.stop_reason not in STOP_REASONS:
            raise ValueError(f"stop_reason must be one of {STOP_REASONS}, got {self.stop_reason!r}")
        if self.success and self.stop_reason != STOP_CALLED:
            raise ValueError("a subtask can only succeed by STOP")
        if not 0.0 <= self.spl <= 1.0:
            raise ValueError(f"SPL must be in [0, 1], got {self.spl}")
        if self.steps < 0 or self.num_agents < 1:
            raise ValueError("steps must be >= 0 and num_agents >= 1")
        if math.isnan(self.dtg) or self.dtg < 0:
            raise ValueError(f"DTG must be >= 0 (inf allowed), got {self.dtg}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SubtaskResult:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown SubtaskResult fields: {sorted(unknown)}")
        return cls(**data)


def score_subtask(
    *,
    episode_id: str,
    position: int,
    category: str,
    kind: str,
    success: bool,
    geodesic_start: float,
    positions: np.ndarray,
    per_agent_dtg: Sequence[float],
    stop_reason: str,
    goal_text: str = "",
    matched_instance: int | None = None,
    step_budget: int = STEP_BUDGET,
    extra: dict[str, Any] | None = None,
) -> SubtaskResult:
    """Build a ``SubtaskResult`` from a team trajectory: path length, SPL and DTG computed here.

    ``positions`` is ``(T+1, N, 2)``: the team before the first and after each of the ``T`` steps. A
    trajectory longer than ``step_budget`` is a caller error (the budget ends the subtask).
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim == 2:
        p = p[:, None, :]
    steps = max(p.shape[0] - 1, 0)
    if steps > step_budget:
        raise ValueError(f"{steps} steps exceed the budget of {step_budget}")
    path = team_path_length(p)
    return SubtaskResult(
        episode_id=episode_id, position=position, category=category, kind=kind, success=bool(success),
        spl=subtask_spl(bool(success), geodesic_start, path), dtg=team_dtg(per_agent_dtg),
        geodesic_start=float(geodesic_start), path_length=path, steps=steps, stop_reason=stop_reason,
        goal_text=goal_text, num_agents=p.shape[1], matched_instance=matched_instance, extra=dict(extra or {}),
        agent_paths=[float(v) for v in step_displacements(p).sum(axis=0)],
    )


@dataclass
class EpisodeResult:
    episode_id: str
    subtasks: list[SubtaskResult]
    scene: str = ""
    num_agents: int = 1
    seed: int | None = None

    def __post_init__(self) -> None:
        for s in self.subtasks:
            if s.episode_id != self.episode_id:
                raise ValueError(f"subtask of episode {s.episode_id!r} inside episode {self.episode_id!r}")

    @property
    def num_success(self) -> int:
        return sum(s.success for s in self.subtasks)

    @property
    def outcome(self) -> str:
        """perfect (every subtask succeeded), partial (some did) or failure (none did)."""
        if self.subtasks and self.num_success == len(self.subtasks):
            return EPISODE_PERFECT
        return EPISODE_PARTIAL if self.num_success > 0 else EPISODE_FAILURE

    def to_dict(self) -> dict[str, Any]:
        return {
            "episode_id": self.episode_id, "scene": self.scene, "num_agents": self.num_agents, "seed": self.seed,
            "subtasks": [s.to_dict() for s in self.subtasks],
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EpisodeResult:
        return cls(
            episode_id=data["episode_id"], scene=data.get("scene", ""), num_agents=data.get("num_agents", 1),
            seed=data.get("seed"), subtasks=[SubtaskResult.from_dict(s) for s in data["subtasks"]],
        )


def bootstrap_ci(
    values: Sequence[float] | np.ndarray,
    n: int = 2000,
    seed: int = 0,
    alpha: float = 0.05,
    groups: Sequence[Any] | None = None,
) -> tuple[float, float]:
    """Percentile bootstrap ``(low, high)`` confidence interval of the mean of ``values``.

    With ``groups`` (one label per value, e.g. the episode id) whole groups are resampled and the pooled
    mean of the drawn values is taken (cluster bootstrap). Deterministic for a given ``seed``.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        raise ValueError("cannot bootstrap an empty sample")
    if not np.all(np.isfinite(v)):
        raise ValueError("values must be finite")
    if n < 1 or not 0.0 < alpha < 1.0:
        raise ValueError(f"need n >= 1 and 0 < alpha < 1, got n={n}, alpha={alpha}")
    rng = np.random.default_rng(seed)
    if groups is None:
        draws = rng.integers(0, v.size, size=(n, v.size))
        means = v[draws].mean(axis=1)
    else:
        labels = list(groups)
        if len(labels) != v.size:
            raise ValueError(f"{len(labels)} group labels for {v.size} values")
        _, inverse = np.unique(np.asarray(labels, dtype=object).astype(str), return_inverse=True)
        sums = np.bincount(inverse, weights=v)
        counts = np.bincount(inverse).astype(np.float64)
        draws = rng.integers(0, sums.size, size=(n, sums.size))
        means = sums[draws].sum(axis=1) / counts[draws].sum(axis=1)
    low, high = np.quantile(means, [alpha / 2.0, 1.0 - alpha / 2.0])
    return float(low), float(high)


def dtg_band(dtg: float) -> str:
    for name, low, high in DTG_BANDS:
        if low <= dtg < high:
            return name
    return DTG_BANDS[-1][0]  # inf (unreachable) is far


def _rates(items: list[SubtaskResult]) -> dict[str, float]:
    return {
        "n": len(items),
        "SR": float(np.mean([s.success for s in items])) if items else 0.0,
        "SPL": float(np.mean([s.spl for s in items])) if items else 0.0,
    }


def path_overhead(subtasks: Iterable[SubtaskResult]) -> float | None:
    """Summed team path over the summed path of each subtask's farthest-walking agent (``None`` without
    per-agent paths or walking). 1.0 for one agent, or when teammates walk in the same steps."""
    scored = [s for s in subtasks if s.agent_paths]
    longest = sum(max(s.agent_paths) for s in scored)
    return float(sum(s.path_length for s in scored) / longest) if longest > 0 else None


def stop_step(subtask: SubtaskResult) -> int | None:
    """The step (1-based, STOP counted) at which the subtask's STOP came; None when the budget ended it.
    Records made before the runners wrote ``extra["stop_step"]`` get the runners' rule: the STOP is the step
    after the last move."""
    if subtask.stop_reason != STOP_CALLED:
        return None
    return int(subtask.extra.get("stop_step", subtask.steps + 1))


def budget_steps(budget: int, every: int = 50) -> list[int]:
    """The budgets a curve is cut at: every ``every`` steps, and the run's own ``budget``."""
    if budget < 1 or every < 1:
        raise ValueError(f"need a budget and a spacing >= 1, got {budget}, {every}")
    return sorted({*range(every, budget, every), int(budget)})


def budget_curve(subtasks: Iterable[SubtaskResult], budgets: Sequence[int]) -> list[dict[str, float]]:
    """SR and SPL of ``subtasks`` cut at each budget B: a subtask succeeds at B when its successful STOP came
    within B steps, and scores its SPL then (0 otherwise). The policy never reads the budget, so for a
    subtask played from a fixed start -- a chain's first -- this is exactly the run a budget of B would have
    given; for later subtasks it is an approximation (with a shorter budget the team would start them
    elsewhere)."""
    items = list(subtasks)
    steps = [stop_step(s) if s.success else None for s in items]
    rows = []
    for b in budgets:
        ok = [k is not None and k <= b for k in steps]
        rows.append({"budget": int(b), "n": len(items),
                     "SR": float(np.mean(ok)) if items else 0.0,
                     "SPL": float(np.mean([s.spl if o else 0.0 for s, o in zip(items, ok, strict=True)])) if items
                     else 0.0})
    return rows


def aggregate(
    results: Iterable[EpisodeResult], bootstrap_samples: int = 2000, seed: int = 0, alpha: float = 0.05
) -> dict[str, Any]:
    """Every summary metric of a run as a JSON-ready dict (keys documented in ``METRIC_DEFINITIONS``)."""
    episodes = list(results)
    subtasks = [s for e in episodes for s in e.subtasks]
    if not subtasks:
        raise ValueError("no subtask results to aggregate")
    success = np.array([s.success for s in subtasks], dtype=np.float64)
    spl = np.array([s.spl for s in subtasks], dtype=np.float64)
    dtg = np.array([s.dtg for s in subtasks], dtype=np.float64)
    episode_of = [s.episode_id for s in subtasks]
    finite = np.isfinite(dtg)
    failed = success == 0.0

    by_category: dict[str, list[SubtaskResult]] = defaultdict(list)
    by_kind: dict[str, list[SubtaskResult]] = defaultdict(list)
    by_position: dict[int, list[SubtaskResult]] = defaultdict(list)
    for s in subtasks:
        by_category[s.category].append(s)
        by_kind[s.kind].append(s)
        by_position[s.position].append(s)

    outcomes = Counter(e.outcome for e in episodes)
    bands = Counter(dtg_band(s.dtg) for s in subtasks if not s.success)
    num_failures = int(failed.sum())
    ci = {"n": bootstrap_samples, "seed": seed, "alpha": alpha}
    return {
        "num_episodes": len(episodes),
        "num_subtasks": len(subtasks),
        "SR": float(success.mean()),
        "SPL": float(spl.mean()),
        "DTG": float(dtg[finite].mean()) if finite.any() else None,  # None, not inf: strict JSON
        "DTG_unreachable": int((~finite).sum()),
        "DTG_failures": float(dtg[failed & finite].mean()) if (failed & finite).any() else 0.0,
        "path_length": float(np.mean([s.path_length for s in subtasks])),
        "path_overhead": path_overhead(subtasks),
        "steps": float(np.mean([s.steps for s in subtasks])),
        "SR_ci95": list(bootstrap_ci(success, groups=episode_of, **ci)),
        "SPL_ci95": list(bootstrap_ci(spl, groups=episode_of, **ci)),
        "episode_success": outcomes[EPISODE_PERFECT] / len(episodes) if episodes else 0.0,
        "per_category": {c: _rates(items) for c, items in sorted(by_category.items())},
        "per_kind": {k: _rates(items) for k, items in sorted(by_kind.items())},
        "by_position": [{"position": p, **_rates(items)} for p, items in sorted(by_position.items())],
        "episode_categories": {
            name: {"count": outcomes[name], "fraction": outcomes[name] / len(episodes) if episodes else 0.0}
            for name in (EPISODE_PERFECT, EPISODE_PARTIAL, EPISODE_FAILURE)
        },
        "failure_dtg_bands": {
            name: {"count": bands[name], "fraction": bands[name] / num_failures if num_failures else 0.0}
            for name, _, _ in DTG_BANDS
        },
        "stop_reasons": dict(sorted(Counter(s.stop_reason for s in subtasks).items())),
        "bootstrap": ci,
        "definitions": METRIC_DEFINITIONS,
    }
