"""Figures of one evaluated episode: the trajectory over the room and the per-step rates (PNG)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")


def trajectory_figure(room: Any, report: Any, path: Path, title: str = "") -> Path:
    """The room, its obstacles (pillars dark, low boxes light), AP and RIS, and each robot's path
    from its start (circle) to its goal (star)."""
    fig, ax = plt.subplots(figsize=(8, 6.4))
    ax.add_patch(Rectangle((0, 0), room.room_x, room.room_y, fill=False, lw=1.5))
    for x0, x1, y0, y1, height in room.obstacles:
        shade = "0.35" if height >= room.ceiling else "0.75"
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color=shade, alpha=0.8))
    ax.plot(room.ap[0], room.ap[1], "k^", ms=12, label="AP")
    if room.ris_enabled:
        ax.plot(room.ris[0], room.ris[1], "ks", ms=10, mfc="none", mew=2, label="RIS (ceiling)")
    positions = report.positions  # per step: X x (x, y)
    for i in range(room.robots):
        xs = [step[i][0] for step in positions]
        ys = [step[i][1] for step in positions]
        colour = _COLOURS[i % len(_COLOURS)]
        ax.plot(xs, ys, "-", color=colour, lw=2, label=f"robot {i}")
        ax.plot(xs[0], ys[0], "o", color=colour, ms=9)
        goal = report.endpoints[i]
        ax.plot(goal[2], goal[3], "*", color=colour, ms=16, mec="k")
    ax.set_xlim(-0.2, room.room_x + 0.2)
    ax.set_ylim(-0.2, room.room_y + 0.2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or f"trajectory: sum-rate {report.sum_rate:.1f} bit/s/Hz, {report.steps} steps")
    ax.legend(loc="upper right", fontsize=8, ncols=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def rates_figure(reports: dict[str, Any], path: Path, robots: int) -> Path:
    """Per-step sum-rate of each policy's episode (top) and the per-robot rates of the first (bottom)."""
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for name, report in reports.items():
        top.plot(range(1, len(report.rates) + 1), [sum(r) for r in report.rates], label=name)
    top.set_ylabel("sum-rate (bit/s/Hz)")
    top.legend(fontsize=8)
    first_name, first = next(iter(reports.items()))
    for i in range(robots):
        bottom.plot(range(1, len(first.rates) + 1), [r[i] for r in first.rates],
                    color=_COLOURS[i % len(_COLOURS)], label=f"robot {i}")
    bottom.set_xlabel("step")
    bottom.set_ylabel(f"rate, {first_name} (bit/s/Hz)")
    bottom.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
