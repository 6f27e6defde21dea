"""Run folder -> ``results.json``, ``subtasks.csv``, ``report.md`` with the paper's tables and figures,
and ``goalvlm eval compare`` for side-by-side (ablation) tables."""

from __future__ import annotations

import csv
import json
import math
import statistics
import sys
from pathlib import Path
from typing import Any

from goalvlm.cli_args import WORLD_NAMES
from goalvlm.evaluation.attribution import FAILURES, failure_counts, failure_lines
from goalvlm.evaluation.budget import budget_lines, budget_summary, write_budget_figure
from goalvlm.evaluation.environment import cpu_text, environment_differences, run_environment, run_environment_ids
from goalvlm.evaluation.oracles import is_oracle
from goalvlm.evaluation.store import RunStore, atomic_write_json, atomic_write_text
from goalvlm.metrics import (
    BUDGET_EXHAUSTED,
    DTG_BANDS,
    STEP_BUDGET,
    STOP_CALLED,
    EpisodeResult,
    aggregate,
    bootstrap_ci,
)

# a bootstrap over fewer episodes than this resamples too few clusters for its interval to mean much
MIN_CI_EPISODES = 10
BAR_COLOUR = "#3a7bd5"

SUBTASK_COLUMNS = [
    "episode_id", "position", "category", "kind", "goal_text", "success", "spl", "dtg", "geodesic_start",
    "path_length", "steps", "stop_reason", "num_agents", "matched_instance", "failure",
]
# columns read from a subtask's extra record (empty for runs that did not record them)
EXTRA_COLUMNS = ("failure",)


def method_label(options: dict[str, Any]) -> str:
    label = options.get("policy", "goalvlm")
    flags = []
    if label == "goalvlm":
        if not options.get("reasoning", True):
            flags.append("no reasoning")
        if not options.get("memory", True):
            flags.append("no memory")
        if options.get("allocation", "greedy") != "greedy":
            flags.append(f"{options['allocation']} allocation")
    if options.get("max_subtasks"):
        flags.append(f"first {options['max_subtasks']} subtasks")
    world = options.get("world") or options.get("house")  # goalvlm eval's option, the distributed mission's
    if world in WORLD_NAMES and world != "default":
        flags.append(f"{world} world")
    flags += [f"{options[part]} {part}" for part in ("detector", "reasoner") if is_oracle(options.get(part))]
    # environment overrides change the method too: a run labelled as the default must be the default
    flags += [f"{k.removeprefix('GOALVLM_')}={v}" for k, v in options.get("env", {}).items()]
    text = f"{label} N={options.get('agents', 1)}"
    return text + (f" ({', '.join(flags)})" if flags else "")


def _fmt(x: float, digits: int = 3) -> str:
    return "inf" if isinstance(x, float) and math.isinf(x) else f"{x:.{digits}f}"


def ci_warning(episodes: int) -> str | None:
    """The caveat for 95 % intervals bootstrapped from ``episodes`` episodes; None from enough of them."""
    if episodes >= MIN_CI_EPISODES:
        return None
    return (f"the 95 % confidence intervals come from {episodes} episode{'s' if episodes != 1 else ''}, fewer than "
            f"{MIN_CI_EPISODES}: a bootstrap over so few is not a reliable interval (run more episodes)")


def bar_chart_figure(labels: list[str], values: list[float], ns: list[int], title: str, ylabel: str):
    """One bar per label with its sample size written on it (``n=1`` too: a bar of one subtask is 0 or 1)."""
    from goalvlm.evaluation.pictures import pyplot, wrap_title

    plt = pyplot()
    width = max(6.0, 0.35 * len(labels) + 2)
    fig, ax = plt.subplots(figsize=(width, 4.5))
    bars = ax.bar(range(len(labels)), values, color=BAR_COLOUR, label=f"{ylabel} (n: subtasks)")
    ax.bar_label(bars, labels=[f"n={n}" for n in ns], padding=2, fontsize=7)
    ax.set_xticks(range(len(labels)), labels, rotation=70, ha="right", fontsize=8)
    ax.set_ylim(0, 1.25)  # room above a full bar for its n and the legend
    ax.set_yticks([0, 0.25, 0.5, 0.75, 1.0])
    ax.set_ylabel(ylabel)
    ax.set_title(wrap_title(title, width, 10), fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


def line_chart_figure(xs: list[int], ys: list[float], ns: list[int], title: str):
    """SR per subtask position, each point labelled with its sample size."""
    from goalvlm.evaluation.pictures import pyplot, wrap_title

    plt = pyplot()
    width = 5.5
    fig, ax = plt.subplots(figsize=(width, 4.0))
    positions = [x + 1 for x in xs]
    ax.plot(positions, ys, marker="o", color=BAR_COLOUR, label="SR (n: subtasks)")
    for x, y, n in zip(positions, ys, ns, strict=True):
        ax.annotate(f"n={n}", (x, y), textcoords="offset points", xytext=(0, 6), ha="center", fontsize=7)
    ax.set_xticks(positions)
    ax.set_xlabel("subtask position in the episode")
    ax.set_ylabel("SR")
    ax.set_ylim(0, 1.25)
    ax.set_yticks([0, 0.25, 0.5, 0.75, 1.0])
    ax.set_title(wrap_title(title, width, 10), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


def _save(fig, path: Path) -> None:
    from goalvlm.evaluation.pictures import pyplot

    fig.savefig(path, dpi=110)
    pyplot().close(fig)


def write_reports(
    store: RunStore,
    options: dict[str, Any],
    args: dict[str, Any] | None = None,
    revision: str | None = None,
    wall_s: float | None = None,
    indices: list[int] | None = None,
    step_budget: int | None = None,
) -> dict[str, Any]:
    """``revision``: what the episodes ran (default: the code's revision now, for a caller that ran them in
    this process or its children). ``step_budget``: the per-subtask budget the run had (default: the
    options', else the evaluation's 500)."""
    if revision is None:
        from goalvlm.evaluation.environment import git_revision

        revision = git_revision()
    records = store.load_episodes()
    if indices is not None:
        wanted = set(indices)
        records = [r for r in records if r.get("index") in wanted]
    records.sort(key=lambda r: r.get("index", 0))
    episodes = [EpisodeResult.from_dict(_restore_infinities(r)) for r in records]
    agg = aggregate(episodes)
    metrics = {
        "SR": agg["SR"], "SPL": agg["SPL"], "DTG": agg["DTG"], "subtasks": agg["num_subtasks"],
        "episodes": agg["num_episodes"],
    }
    steps_total = sum(r.get("agent_steps", 0) for r in records)
    compute_s = sum(r.get("wall_s", 0.0) for r in records)
    summary = {
        "method": method_label(options),
        "options": options,
        "command_args": args or {},
        "git_revision": revision,
        "environment": run_environment(records),
        "environments": run_environment_ids(records),
        "episode_seeds": [{"episode_id": r["episode_id"], "index": r.get("index"), "seed": r.get("seed")}
                          for r in records],
        "metrics": metrics,
        "aggregate": agg,
        "failure_attribution": failure_attribution(records),
        "budget_curve": budget_summary([s for e in episodes for s in e.subtasks],
                                       int(step_budget or options.get("step_budget") or STEP_BUDGET)),
        "timing": {"wall_s_this_invocation": wall_s, "episode_compute_s": compute_s,
                   "agent_steps": steps_total,
                   "agent_steps_per_s_per_worker": steps_total / compute_s if compute_s else None},
    }
    atomic_write_json(store.root / "results.json", summary)

    lines = []
    for r in records:
        for s in r["subtasks"]:
            extra = s.get("extra", {})
            lines.append({k: extra.get(k) if k in EXTRA_COLUMNS else s.get(k) for k in SUBTASK_COLUMNS})
    csv_path = store.root / "subtasks.csv"
    tmp = csv_path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=SUBTASK_COLUMNS)
        writer.writeheader()
        writer.writerows(lines)
    tmp.replace(csv_path)

    figures = store.root / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    cats = sorted(agg["per_category"].items(), key=lambda kv: (-kv[1]["SR"], kv[0]))
    _save(bar_chart_figure([c for c, _ in cats], [v["SR"] for _, v in cats], [v["n"] for _, v in cats],
                           f"SR per category ({method_label(options)})", "SR"), figures / "sr_per_category.png")
    pos = agg["by_position"]
    _save(line_chart_figure([p["position"] for p in pos], [p["SR"] for p in pos], [p["n"] for p in pos],
                            f"SR by subtask position ({method_label(options)})"), figures / "sr_by_position.png")
    write_budget_figure(summary["budget_curve"], figures / "sr_spl_by_budget.png",
                        f"SR and SPL against the step budget ({method_label(options)})")
    atomic_write_text(store.root / "report.md", render_markdown(summary, records))
    return summary


def failure_attribution(records: list[dict[str, Any]]) -> dict[str, Any] | None:
    """``results.json``'s failure attribution (``goalvlm.evaluation.attribution``): per category its count and
    fraction of the failures, and what it means; ``None`` for a run that did not record one."""
    counts = failure_counts([s for r in records for s in r["subtasks"]])
    if counts is None:
        return None
    return {"categories": counts, "definitions": dict(FAILURES)}


def stamp_revision(store: RunStore, revision: str) -> None:
    """Name ``revision`` as what a finished run folder's episodes ran, in ``results.json`` and ``report.md``
    (for a run whose reports were written by a process that could not know it)."""
    path = store.root / "results.json"
    summary = json.loads(path.read_text())
    old = summary.get("git_revision")
    if old == revision:
        return
    summary["git_revision"] = revision
    atomic_write_json(path, summary)
    report = store.root / "report.md"
    if report.exists():  # the line render_markdown wrote; the rest of the report stays as it is
        atomic_write_text(report, report.read_text().replace(f"git `{old}`", f"git `{revision}`", 1))


def _restore_infinities(record: dict[str, Any]) -> dict[str, Any]:
    """Episode files are strict JSON (unreachable distances stored as null); metrics want inf back."""
    out = dict(record)
    out["subtasks"] = [
        {**s, **{k: math.inf for k in ("dtg", "geodesic_start") if s.get(k) is None}} for s in record["subtasks"]
    ]
    return out


def render_markdown(summary: dict[str, Any], records: list[dict[str, Any]]) -> str:
    agg = summary["aggregate"]
    m = summary["metrics"]
    out = [f"# Evaluation: {summary['method']}", ""]
    o = summary["options"]
    world = f"world `{o['world']}`, " if o.get("world") else ""
    out += [f"{world}split `{o['split']}`, {m['episodes']} episodes, {m['subtasks']} subtasks, "
            f"detector `{o['detector']}`, reasoner `{o['reasoner']}`, allocation `{o['allocation']}`, "
            f"git `{summary['git_revision']}`", ""]
    oracles = [f"{o[part]} {part}" for part in ("detector", "reasoner") if is_oracle(o.get(part))]
    if oracles:
        verb = "reads" if len(oracles) == 1 else "read"
        out += [f"> **Upper bound**: the {' and the '.join(oracles)} {verb} the simulator's ground truth "
                "(goalvlm.evaluation.oracles); no deployed system can do this.", ""]
    out += environment_lines(summary)
    out += ["## Main results", "", "| Method | N | SR | SR 95% CI | SPL | SPL 95% CI | DTG (m) | episodes perfect |",
            "|---|---|---|---|---|---|---|---|"]
    sr_lo, sr_hi = agg["SR_ci95"]
    spl_lo, spl_hi = agg["SPL_ci95"]
    out.append(f"| {summary['method']} | {o['agents']} | {_fmt(agg['SR'])} | [{_fmt(sr_lo)}, {_fmt(sr_hi)}] | "
               f"{_fmt(agg['SPL'])} | [{_fmt(spl_lo)}, {_fmt(spl_hi)}] | {_fmt(agg['DTG'], 2)} | "
               f"{_fmt(agg['episode_success'])} |")
    warning = ci_warning(int(m["episodes"]))
    if warning:
        out += ["", f"> **Warning**: {warning}."]
    out += ["", "## Success categories (episodes)", "", "| category | count | fraction |", "|---|---|---|"]
    for name, v in agg["episode_categories"].items():
        out.append(f"| {name} | {v['count']} | {_fmt(v['fraction'])} |")
    out += ["", "## Failure breakdown by distance to goal at termination", "",
            "| DTG band | failures | fraction of failures |", "|---|---|---|"]
    for name, _, _ in DTG_BANDS:
        v = agg["failure_dtg_bands"][name]
        out.append(f"| {name} | {v['count']} | {_fmt(v['fraction'])} |")
    out += ["", "Stop reasons: " + ", ".join(f"{k} {v}" for k, v in agg["stop_reasons"].items()), ""]
    if agg.get("path_overhead") is not None:
        out += [f"Path: {agg['path_length']:.2f} m per subtask on average; path overhead {agg['path_overhead']:.2f} "
                "(team path over the longest single-agent path: what walking at different times costs).", ""]
    out += search_phases_lines(records)
    out += failure_lines([s for r in records for s in r["subtasks"]])
    out += wrong_stop_lines(records)
    out += ["## SR by subtask kind", "", "| kind | n | SR | SPL |", "|---|---|---|---|"]
    for k, v in agg["per_kind"].items():
        out.append(f"| {k} | {v['n']} | {_fmt(v['SR'])} | {_fmt(v['SPL'])} |")
    out += ["", "## Per-category SR", "", "![SR per category](figures/sr_per_category.png)", "",
            "| category | n | SR | SPL |", "|---|---|---|---|"]
    for c, v in sorted(agg["per_category"].items(), key=lambda kv: (-kv[1]["n"], kv[0])):
        out.append(f"| {c} | {v['n']} | {_fmt(v['SR'])} | {_fmt(v['SPL'])} |")
    out += ["", "## SR by subtask position", "", "![SR by position](figures/sr_by_position.png)", "",
            "| position | n | SR | SPL |", "|---|---|---|---|"]
    for p in agg["by_position"]:
        out.append(f"| {p['position'] + 1} | {p['n']} | {_fmt(p['SR'])} | {_fmt(p['SPL'])} |")
    out += [""] + budget_lines(summary.get("budget_curve"), "figures/sr_spl_by_budget.png")
    pictures = [r for r in records if r.get("trajectory_picture")]
    if pictures:
        out += ["", "## Trajectories", ""]
        for r in pictures:
            out += [f"### {r['episode_id']}", "", f"![trajectory]({r['trajectory_picture']})", ""]
    t = summary["timing"]
    if t.get("agent_steps_per_s_per_worker"):
        out += ["", f"Throughput: {t['agent_steps']} agent steps, "
                    f"{t['agent_steps_per_s_per_worker']:.1f} agent steps/s per worker."]
    out += ["", "## Definitions", ""]
    out += [f"- **{k}**: {v}" for k, v in agg["definitions"].items()]
    return "\n".join(out) + "\n"


def environment_lines(summary: dict[str, Any]) -> list[str]:
    """Where the run ran, and a warning when its episodes come from more than one environment."""
    env = summary.get("environment")
    if not env:
        return []
    packages = ", ".join(f"{k} {v}" for k, v in env["packages"].items() if v)
    out = [f"environment `{', '.join(summary['environments'])}`: Python {env['python']}, {cpu_text(env['cpu'])}, "
           f"{packages}", ""]
    if len(summary["environments"]) > 1:
        counts = ", ".join(f"`{k}` {n}" for k, n in summary["environments"].items())
        out += [f"**Mixed run**: its episodes ran in {len(summary['environments'])} environments ({counts} "
                "episodes); runs are deterministic within one environment only.", ""]
    return out


def search_phases_lines(records: list[dict[str, Any]]) -> list[str]:
    """Where the steps of the subtasks go (``goalvlm.evaluation.runner.SearchPhases``), and how the
    failures ended; nothing for runs recorded before the phases were. "In view -> confirmed" is negative
    where a confirmation came from fewer pixels of the target than the in-view threshold."""
    subtasks = [s for r in records for s in r["subtasks"]]
    recorded = [s for s in subtasks if "confirmed_step" in s.get("extra", {})]
    if not recorded:
        return []
    found = [s for s in recorded if s["success"]]
    wrong = sum(1 for s in recorded if s["stop_reason"] == STOP_CALLED and not s["success"])
    budget = sum(1 for s in recorded if s["stop_reason"] == BUDGET_EXHAUSTED)
    out = ["## Search phases", "",
           f"Of {len(recorded)} subtasks: {len(found)} found, {wrong} ended by a STOP away from every target, "
           f"{budget} by the step budget. Steps of the found ones (mean, median):", "",
           "| phase | subtasks | mean steps | median steps |", "|---|---|---|---|"]
    timed = [(s["extra"], s) for s in found
             if s["extra"].get("first_sight_step") is not None and s["extra"].get("confirmed_step") is not None]
    spans = [
        ("start -> a target in view", [e["first_sight_step"] for e, _ in timed]),
        ("in view -> goal confirmed", [e["confirmed_step"] - e["first_sight_step"] for e, _ in timed]),
        ("confirmed -> STOP", [s["steps"] - e["confirmed_step"] for e, s in timed]),
        ("start -> STOP", [s["steps"] for _, s in timed]),
    ]
    if timed:
        out += [f"| {name} | {len(v)} | {sum(v) / len(v):.1f} | {statistics.median(v):g} |" for name, v in spans]
    return out + [""]


def wrong_stop_lines(records: list[dict[str, Any]]) -> list[str]:
    """The STOPs away from every target by what was taken for the goal (``runner._stopped_at``: the object
    nearest the stopping agent's goal point): look-alikes, a broader kind, or nothing there at all.
    Nothing for runs recorded before that was."""
    wrong = [s for r in records for s in r["subtasks"]
             if s["stop_reason"] == STOP_CALLED and not s["success"] and "stopped_at_category" in s.get("extra", {})]
    if not wrong:
        return []
    metres: dict[tuple[str, str], list[float]] = {}
    for s in wrong:
        metres.setdefault((s["category"], s["extra"]["stopped_at_category"]), []).append(s["extra"]["stopped_at_m"])
    out = ["## STOPs away from every target: what was taken for the goal", "",
           "The scene object nearest the stopping agent's goal point (its floor footprint), by the goal's "
           "category.", "", "| goal category | taken for it | STOPs | median m from it |", "|---|---|---|---|"]
    for (goal, taken), m in sorted(metres.items(), key=lambda kv: (-len(kv[1]), kv[0])):
        out.append(f"| {goal} | {taken} | {len(m)} | {statistics.median(m):.2f} |")
    return out + [""]


def compare_table(folders: list[Path]) -> str:
    rows = []
    for folder in folders:
        path = folder / "results.json"
        if not path.exists():
            raise ValueError(f"{folder} has no results.json (run goalvlm eval --out {folder} first)")
        s = json.loads(path.read_text())
        a = s["aggregate"]
        rows.append((s["method"], str(folder), a))
    head = ("| Method | run | subtasks | SR | SR 95% CI | SPL | SPL 95% CI | DTG (m) | perfect | partial | failure |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    few = []
    for method, folder, a in rows:
        ec = a["episode_categories"]
        n = int(a.get("num_episodes", 0))
        mark = f" ({n} ep.)" if ci_warning(n) else ""
        if mark:
            few.append(folder)
        lines.append(
            f"| {method} | {folder} | {a['num_subtasks']} | {_fmt(a['SR'])} | [{_fmt(a['SR_ci95'][0])}, "
            f"{_fmt(a['SR_ci95'][1])}]{mark} | {_fmt(a['SPL'])} | [{_fmt(a['SPL_ci95'][0])}, "
            f"{_fmt(a['SPL_ci95'][1])}]{mark} | {_fmt(a['DTG'], 2)} | {_fmt(ec['perfect']['fraction'])} | "
            f"{_fmt(ec['partial']['fraction'])} | {_fmt(ec['failure']['fraction'])} |"
        )
    if few:
        lines += ["", f"Warning: the intervals marked (N ep.) come from fewer than {MIN_CI_EPISODES} episodes "
                      f"({', '.join(few)}): a bootstrap over so few is not a reliable interval."]
    return "\n".join(lines)


def _subtask_outcomes(folder: Path) -> dict[str, list[dict[str, Any]]]:
    """Per episode id, its subtask records in chain order."""
    if not (folder / "episodes").is_dir():
        raise ValueError(f"{folder} has no episodes/ (run goalvlm eval --out {folder} first)")
    records = RunStore(folder).load_episodes()
    return {e["episode_id"]: sorted(e["subtasks"], key=lambda s: s["position"]) for e in records}


def _outcome(subtask: dict[str, Any]) -> tuple:
    """What must match for two runs to leave a subtask in the same state: its result, its start distance, and
    how far each agent walked (a teammate that walked elsewhere changes the next subtask's start, even when
    success, SPL and steps are the same). Rounded, so runs from other machines pair."""
    return (subtask["success"], subtask["steps"], round(subtask["spl"], 9), round(subtask["geodesic_start"], 6),
            tuple(round(p, 6) for p in subtask.get("agent_paths") or ()))


def first_divergences(base: Path, other: Path) -> list[dict[str, Any]]:
    """Per episode both runs hold, the first subtask whose outcome (``_outcome``) differs.

    A subtask starts where the team stood at the end of the previous one, so after the first difference the
    two runs play different episodes and later subtasks differ by chance. Up to the first difference both saw
    the same start state: that subtask is a paired comparison of the two policies, the rest is not."""
    a, b = _subtask_outcomes(base), _subtask_outcomes(other)
    out = []
    for episode in sorted(set(a) & set(b)):
        for sa, sb in zip(a[episode], b[episode], strict=False):
            if _outcome(sa) != _outcome(sb):
                out.append({"episode_id": episode, "position": sa["position"], "goal_text": sa["goal_text"],
                            "geodesic_start": sa["geodesic_start"], "base": sa, "other": sb})
                break
    return out


def chain_differences(base: Path, other: Path) -> dict[str, Any] | None:
    """``other`` minus ``base`` over the subtasks both runs hold (same episode, same position): SR and SPL
    differences with a 95 % cluster bootstrap over episodes. Whole chains, so later subtasks differ partly by
    chance (see ``first_divergences``); the interval says whether the gap between the two runs' totals is
    more than the episodes' spread. ``None`` when the runs share no subtask."""
    a, b = _subtask_outcomes(base), _subtask_outcomes(other)
    d_success, d_spl, episodes = [], [], []
    for episode in sorted(set(a) & set(b)):
        by_position = {s["position"]: s for s in b[episode]}
        for sa in a[episode]:
            sb = by_position.get(sa["position"])
            if sb is not None:
                d_success.append(float(sb["success"]) - float(sa["success"]))
                d_spl.append(float(sb["spl"]) - float(sa["spl"]))
                episodes.append(episode)
    if not episodes:
        return None
    return {"episodes": len(set(episodes)), "subtasks": len(episodes),
            "SR": sum(d_success) / len(episodes), "SR_ci95": bootstrap_ci(d_success, groups=episodes),
            "SPL": sum(d_spl) / len(episodes), "SPL_ci95": bootstrap_ci(d_spl, groups=episodes)}


def paired_table(base: Path, other: Path) -> str:
    diffs = first_divergences(base, other)
    chains = chain_differences(base, other)
    gained = sum(d["other"]["success"] and not d["base"]["success"] for d in diffs)
    lost = sum(d["base"]["success"] and not d["other"]["success"] for d in diffs)
    d_spl = sum(d["other"]["spl"] - d["base"]["spl"] for d in diffs)
    lines = [f"First divergence per episode, {base} -> {other}: {len(diffs)} subtasks, successes "
             f"+{gained} / -{lost}, summed SPL change {d_spl:+.2f}", ""]
    if chains is not None:
        lines += [f"Whole chains, {other} minus {base}, {chains['subtasks']} subtasks of {chains['episodes']} "
                  f"episodes (95 % bootstrap over episodes): SR {chains['SR']:+.3f} "
                  f"[{chains['SR_ci95'][0]:+.3f}, {chains['SR_ci95'][1]:+.3f}], SPL {chains['SPL']:+.3f} "
                  f"[{chains['SPL_ci95'][0]:+.3f}, {chains['SPL_ci95'][1]:+.3f}]", ""]
        warning = ci_warning(chains["episodes"])
        if warning:
            lines += [f"Warning: {warning}.", ""]
    lines += ["| episode | subtask | goal | l (m) | success | SPL | steps |", "|---|---|---|---|---|---|---|"]
    for d in diffs:
        x, y = d["base"], d["other"]
        lines.append(f"| {d['episode_id']} | {d['position']} | {d['goal_text']} | {_fmt(d['geodesic_start'], 1)} | "
                     f"{x['success']} -> {y['success']} | {_fmt(x['spl'], 2)} -> {_fmt(y['spl'], 2)} | "
                     f"{x['steps']} -> {y['steps']} |")
    return "\n".join(lines)


def environment_notes(folders: list[Path]) -> list[str]:
    """Warnings for ``compare``: runs (or a run's episodes) from different environments, and runs that did not
    record theirs. Against the first run that has a record."""
    runs = [(folder, json.loads((folder / "results.json").read_text())) for folder in folders]
    unrecorded = [str(f) for f, s in runs if not s.get("environment")]
    recorded = [(f, s) for f, s in runs if s.get("environment")]
    out = []
    for folder, s in recorded:
        if len(s.get("environments", {})) > 1:
            out.append(f"Note: {folder} is a mixed run (episodes from {len(s['environments'])} environments).")
    if recorded:
        base_folder, base = recorded[0]
        for folder, s in recorded[1:]:
            diff = environment_differences(base["environment"], s["environment"])
            if diff:
                out.append(f"Note: {folder} ran in another environment than {base_folder} ({'; '.join(diff)}): "
                           "runs are deterministic within one environment only, so the gap holds the "
                           "environment's share too.")
    if unrecorded and len(runs) > 1:
        out.append(f"Note: no environment recorded for {', '.join(unrecorded)} (run before the record existed).")
    return out


def compare_main(argv: list[str]) -> int:
    from goalvlm.cli_args import ArgumentParser, one_line

    p = ArgumentParser(prog="goalvlm eval compare", description="side-by-side table of eval runs")
    p.add_argument("runs", nargs="+", type=Path, help="run folders of goalvlm eval; the first is the base")
    p.add_argument("--paired", action="store_true",
                   help="also list, per episode, the first subtask where each run differs from the first run "
                        "(the only subtasks both played from the same start state)")
    args = p.parse_args(argv)
    try:
        print(compare_table(args.runs))
        notes = environment_notes(args.runs)
        if notes:
            print()
            print("\n".join(notes))
        if args.paired:
            for other in args.runs[1:]:
                print()
                print(paired_table(args.runs[0], other))
    except ValueError as exc:
        print(f"goalvlm eval compare: {one_line(exc)}", file=sys.stderr)
        return 2
    except (OSError, KeyError) as exc:  # a results.json that cannot be read, or is not one of goalvlm eval
        print(f"goalvlm eval compare: cannot read the runs: {type(exc).__name__}: {one_line(exc)}", file=sys.stderr)
        return 1
    return 0
