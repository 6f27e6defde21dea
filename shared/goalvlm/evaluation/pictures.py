"""Top-down pictures of an episode: the house's navigable floor, the team's fused map, the trajectories,
the targets and the STOPs; and the helpers the report's charts share (titles wrapped to the figure)."""

from __future__ import annotations

import io
import textwrap
from pathlib import Path
from typing import Any

import numpy as np

from goalvlm.mapping import EXPLORED, OBSTACLE

SUCCESS_COLOUR = "#2ca02c"
FAILURE_COLOUR = "#d62728"
# no reds or greens: an agent's track must never read as a found or a missed target
AGENT_COLOURS = ["#1f77b4", "#ff7f0e", "#9467bd", "#17becf", "#e377c2", "#8c564b", "#393b79", "#7f7f7f"]
MARGIN_M = 0.5  # around what the picture shows, so edge markers are not cut in half


def pyplot():
    """matplotlib's pyplot on the file-only backend (runs without a display, in worker processes too)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def wrap_title(text: str, width_in: float, fontsize: float) -> str:
    """``text`` broken into lines that fit a figure ``width_in`` inches wide at ``fontsize`` points: an axes
    title is centred over the axes (about 85 % of the figure) and a glyph averages up to 0.6 em."""
    chars = max(20, int(0.85 * width_in * 72 / (0.6 * fontsize)))
    return "\n".join(textwrap.wrap(text, chars)) or text


def _extent(frame) -> list[float]:
    size = frame.size_cells * frame.resolution_m
    return [frame.ox, frame.ox + size, frame.oy, frame.oy + size]


def _cells_bounds(mask: np.ndarray, frame) -> tuple[float, float, float, float] | None:
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return None
    r = frame.resolution_m
    return (frame.ox + cols.min() * r, frame.ox + (cols.max() + 1) * r,
            frame.oy + rows.min() * r, frame.oy + (rows.max() + 1) * r)


def content_bounds(trace) -> tuple[float, float, float, float] | None:
    """x0, x1, y0, y1 (metres) of everything the picture shows -- the navigable floor, the explored map,
    the trajectories, the targets and the STOPs -- with ``MARGIN_M`` around; None when there is nothing."""
    boxes = []
    if trace.navigable is not None and trace.nav_frame is not None:
        boxes.append(_cells_bounds(np.asarray(trace.navigable) > 0, trace.nav_frame))
    if trace.fused is not None and trace.frame is not None:
        boxes.append(_cells_bounds(np.asarray(trace.fused[EXPLORED]) > 0.5, trace.frame))
    points = [p for traj in trace.trajectories for p in traj] + [(s["x"], s["y"]) for s in trace.stops]
    for t in trace.targets:
        for x0, y0, x1, y1 in t["boxes"]:
            points += [(x0, y0), (x1, y1)]
    if points:
        xy = np.asarray(points, dtype=float)
        boxes.append((xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max()))
    boxes = [b for b in boxes if b is not None]
    if not boxes:
        return None
    b = np.asarray(boxes)
    return (b[:, 0].min() - MARGIN_M, b[:, 1].max() + MARGIN_M, b[:, 2].min() - MARGIN_M, b[:, 3].max() + MARGIN_M)


def episode_figure(trace, result, title: str | None = None):
    """The episode picture as a matplotlib figure (``draw_episode`` saves it)."""
    plt = pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Rectangle

    width = 12.0
    bounds = content_bounds(trace)
    # each panel as tall as the house is deep at its width, within reason; plus room for title and legend
    shape = 1.0 if bounds is None else (bounds[3] - bounds[2]) / max(bounds[1] - bounds[0], 1e-6)
    fig, axes = plt.subplots(1, 2, figsize=(width, min(max(0.45 * width * shape, 3.0), 8.0) + 1.8))
    ax_house, ax_map = axes
    if trace.navigable is not None:
        ax_house.imshow(trace.navigable, origin="lower", extent=_extent(trace.nav_frame), cmap="Greys_r",
                        vmin=-0.5, vmax=1.5, interpolation="nearest")
    if trace.fused is not None:
        fused = trace.fused
        img = np.ones((*fused.shape[1:], 3), np.float32)
        explored = fused[EXPLORED] > 0.5
        img[explored] = (0.85, 0.92, 1.0)
        img[fused[OBSTACLE] > 0.5] = (0.15, 0.15, 0.15)
        ax_map.imshow(img, origin="lower", extent=_extent(trace.frame), interpolation="nearest")
    subtasks = {s.position: s for s in result.subtasks}
    for ax in axes:
        for k, t in enumerate(trace.targets):
            for x0, y0, x1, y1 in t["boxes"]:
                ok = subtasks.get(k) is not None and subtasks[k].success
                ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=1.5,
                                       ec=SUCCESS_COLOUR if ok else FAILURE_COLOUR))
                ax.annotate(str(k + 1), (x1, y1), fontsize=7, color="black")
        for i, traj in enumerate(trace.trajectories):
            xy = np.asarray(traj)
            colour = AGENT_COLOURS[i % len(AGENT_COLOURS)]
            ax.plot(xy[:, 0], xy[:, 1], "-", lw=1.0, color=colour)
            ax.plot(xy[0, 0], xy[0, 1], "o", color=colour, ms=5)
        for s in trace.stops:
            ax.plot(s["x"], s["y"], "*", ms=12, color=SUCCESS_COLOUR if s["success"] else FAILURE_COLOUR,
                    markeredgecolor="black", markeredgewidth=0.5)
        if bounds is not None:
            ax.set_xlim(bounds[0], bounds[1])
            ax.set_ylim(bounds[2], bounds[3])
        ax.set_aspect("equal", adjustable="box")  # metres stay square; the axes take the content's shape
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    ax_house.set_title("house (navigable floor), targets, trajectories", fontsize=10)
    ax_map.set_title("team's fused map", fontsize=10)
    handles = [Line2D([], [], color=AGENT_COLOURS[i % len(AGENT_COLOURS)], marker="o", ms=4, label=f"agent {i}")
               for i in range(len(trace.trajectories))]
    handles += [Patch(fill=False, ec=SUCCESS_COLOUR, lw=1.5, label="target found"),
                Patch(fill=False, ec=FAILURE_COLOUR, lw=1.5, label="target missed"),
                Line2D([], [], ls="", marker="*", ms=10, color=SUCCESS_COLOUR, markeredgecolor="black",
                       label="STOP at a target"),
                Line2D([], [], ls="", marker="*", ms=10, color=FAILURE_COLOUR, markeredgecolor="black",
                       label="STOP elsewhere")]
    columns = min(len(handles), 8)
    fig.legend(handles=handles, loc="lower center", ncol=columns, fontsize=8, frameon=False)
    lines = [f"{s.position + 1}. {textwrap.shorten(s.goal_text, 60, placeholder=' ...')}: "
             f"{'ok' if s.success else 'fail'} (SPL {s.spl:.2f})"
             for s in result.subtasks]
    text = title or f"{result.episode_id}: " + "; ".join(lines[:4]) + (" ..." if len(lines) > 4 else "")
    fig.suptitle(wrap_title(text, width, 9), fontsize=9)
    legend_in = 0.3 * -(-len(handles) // columns)
    fig.tight_layout(rect=(0, legend_in / fig.get_size_inches()[1], 1, 1))
    return fig


def episode_png(episode, trace, result, title: str | None = None) -> bytes:
    """The episode picture as PNG bytes: what a worker without the run folder's filesystem sends back."""
    plt = pyplot()
    fig = episode_figure(trace, result, title)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    plt.close(fig)
    return buffer.getvalue()


def draw_episode(path: Path, episode, trace, result, title: str | None = None) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(episode_png(episode, trace, result, title))


def summary_lines(result) -> list[dict[str, Any]]:
    return [{"subtask": s.position + 1, "goal": s.goal_text, "success": s.success, "spl": s.spl}
            for s in result.subtasks]
