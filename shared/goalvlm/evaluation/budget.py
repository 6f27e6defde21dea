"""SR and SPL against the step budget, from one run: ``results.json``'s ``budget_curve``, a section of
``report.md`` and ``figures/sr_spl_by_budget.png``.

Cutting a run at a budget B is exact for a chain's first subtasks (the policy never reads the budget, so a
run with budget B plays them step for step as this one did, until B) and an approximation for the others
(``goalvlm.metrics.budget_curve``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from goalvlm.metrics import SubtaskResult, budget_curve, budget_steps

CURVE_EVERY = 50  # steps between two budgets of the curve
FIRST_COLOUR, ALL_COLOUR = "#3a7bd5", "#7f7f7f"
DEFINITION = ("SR and SPL as if the per-subtask budget had been B: a subtask counts as a success when its "
              "successful STOP came within B steps, with its SPL then (0 otherwise); exact for the first subtask "
              "of every chain, an approximation for all subtasks (a shorter budget would start later subtasks "
              "elsewhere)")


def budget_summary(subtasks: list[SubtaskResult], budget: int) -> dict[str, Any]:
    """``results.json``'s ``budget_curve`` of a run whose per-subtask budget was ``budget``."""
    budgets = budget_steps(budget, CURVE_EVERY)
    first = [s for s in subtasks if s.position == 0]
    return {"step_budget": int(budget), "budgets": budgets, "first_subtasks": budget_curve(first, budgets),
            "all_subtasks_approximate": budget_curve(subtasks, budgets), "definition": DEFINITION}


def budget_figure(curve: dict[str, Any], title: str):
    """SR (solid) and SPL (dashed) against the budget: the first subtasks, and all subtasks (approximate)."""
    from goalvlm.evaluation.pictures import pyplot, wrap_title

    plt = pyplot()
    width = 5.5
    fig, ax = plt.subplots(figsize=(width, 4.0))
    xs = curve["budgets"]
    for key, colour, name in (("first_subtasks", FIRST_COLOUR, "first subtasks"),
                              ("all_subtasks_approximate", ALL_COLOUR, "all subtasks (approx.)")):
        rows = curve[key]
        n = rows[0]["n"] if rows else 0
        ax.plot(xs, [r["SR"] for r in rows], color=colour, marker="o", markersize=3, label=f"SR, {name}, n={n}")
        ax.plot(xs, [r["SPL"] for r in rows], color=colour, linestyle="--", label=f"SPL, {name}")
    ax.set_xlabel("step budget per subtask")
    ax.set_xlim(0, curve["step_budget"])
    ax.set_ylim(0, 1.05)
    ax.set_title(wrap_title(title, width, 10), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    return fig


def budget_lines(curve: dict[str, Any] | None, picture: str | None = None) -> list[str]:
    """``report.md``'s section; nothing for a run without a curve."""
    if not curve or not curve["budgets"]:
        return []
    first, every = curve["first_subtasks"], curve["all_subtasks_approximate"]
    n_first = first[0]["n"] if first else 0
    out = ["## SR and SPL against the step budget", "",
           f"The run cut at every budget B up to its own ({curve['step_budget']} steps): {DEFINITION}.", ""]
    if picture:
        out += [f"![SR and SPL against the step budget]({picture})", ""]
    out += [f"| budget | SR, first subtasks (n={n_first}) | SPL, first subtasks | SR, all subtasks (approx., "
            f"n={every[0]['n'] if every else 0}) | SPL, all subtasks (approx.) |", "|---|---|---|---|---|"]
    for f, a in zip(first, every, strict=True):
        out.append(f"| {f['budget']} | {f['SR']:.3f} | {f['SPL']:.3f} | {a['SR']:.3f} | {a['SPL']:.3f} |")
    return out + [""]


def write_budget_figure(curve: dict[str, Any], path: Path, title: str) -> None:
    from goalvlm.evaluation.pictures import pyplot

    fig = budget_figure(curve, title)
    fig.savefig(path, dpi=110)
    pyplot().close(fig)
