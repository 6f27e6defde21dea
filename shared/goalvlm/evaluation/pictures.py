"""Top-down pictures of an episode: the house's navigable floor, the team's fused map, the trajectories,
the targets and the STOPs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from goalvlm.mapping import EXPLORED, OBSTACLE

AGENT_COLOURS = ["#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#bfef45"]


def _extent(frame) -> list[float]:
    size = frame.size_cells * frame.resolution_m
    return [frame.ox, frame.ox + size, frame.oy, frame.oy + size]


def draw_episode(path: Path, episode, trace, result, title: str | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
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
                                       ec="#2ca02c" if ok else "#d62728"))
                ax.annotate(str(k + 1), (x1, y1), fontsize=7, color="black")
        for i, traj in enumerate(trace.trajectories):
            xy = np.asarray(traj)
            ax.plot(xy[:, 0], xy[:, 1], "-", lw=1.0, color=AGENT_COLOURS[i % len(AGENT_COLOURS)],
                    label=f"agent {i}")
            ax.plot(xy[0, 0], xy[0, 1], "o", color=AGENT_COLOURS[i % len(AGENT_COLOURS)], ms=5)
        for s in trace.stops:
            ax.plot(s["x"], s["y"], "*", ms=12, color="#2ca02c" if s["success"] else "#d62728",
                    markeredgecolor="black", markeredgewidth=0.5)
        if trace.nav_frame is not None:
            e = _extent(trace.nav_frame)
            ax.set_xlim(e[0], e[1])
            ax.set_ylim(e[2], e[3])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    ax_house.set_title("house (navigable floor), targets, trajectories")
    ax_map.set_title("team's fused map")
    ax_house.legend(loc="upper right", fontsize=7)
    lines = [f"{s.position + 1}. {s.goal_text[:48]}: {'ok' if s.success else 'fail'} (SPL {s.spl:.2f})"
             for s in result.subtasks]
    fig.suptitle(title or f"{result.episode_id}: " + "; ".join(lines[:3]) + (" ..." if len(lines) > 3 else ""),
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def summary_lines(result) -> list[dict[str, Any]]:
    return [{"subtask": s.position + 1, "goal": s.goal_text, "success": s.success, "spl": s.spl}
            for s in result.subtasks]
