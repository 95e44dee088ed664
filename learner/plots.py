"""Figures of one evaluated episode: the trajectory over the room and the per-step rates (PNG)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from risnoma.actors.room.plots import best_single_rates, draw_room  # noqa: E402

_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")


def trajectory_figure(room: Any, report: Any, path: Path, title: str = "") -> Path:
    """Each robot's path from its start (circle) to its goal (star) over the room (obstacles, AP,
    RIS, bands: `actors.room.plots.draw_room`) and its best single-robot rate per cell (the heat
    map of `risnoma room map`), so a path through the bright cells shows."""
    import numpy as np
    from matplotlib.colors import LogNorm

    fig, ax = plt.subplots(figsize=(10.6, 6.4))
    rates = best_single_rates(room)
    finite = rates[np.isfinite(rates)]
    image = ax.imshow(
        rates.T,
        origin="lower",
        extent=(0, room.room_x, 0, room.room_y),
        cmap="Greys",
        norm=LogNorm(vmin=max(float(finite.min()), 1e-4), vmax=float(finite.max())),
        interpolation="nearest",
        zorder=0,
        alpha=0.55,
    )
    fig.colorbar(image, ax=ax, fraction=0.03, pad=0.01, label="best single-robot rate (bit/s/Hz)")
    draw_room(ax, room)
    positions = report.positions  # per step: X x (x, y)
    for i in range(room.robots):
        xs = [step[i][0] for step in positions]
        ys = [step[i][1] for step in positions]
        colour = _COLOURS[i % len(_COLOURS)]
        ax.plot(xs, ys, "-", color=colour, lw=2, label=f"robot {i}", zorder=7)
        ax.plot(xs[0], ys[0], "o", color=colour, ms=9, zorder=8, clip_on=False)
        goal = report.endpoints[i]
        ax.plot(goal[2], goal[3], "*", color=colour, ms=16, mec="k", zorder=8, clip_on=False)
    ax.set_title(title or f"trajectory: sum-rate {report.sum_rate:.1f} bit/s/Hz, {report.steps} steps")
    ax.legend(loc="upper left", bbox_to_anchor=(1.16, 1.0), fontsize=8)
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
        bottom.plot(
            range(1, len(first.rates) + 1),
            [r[i] for r in first.rates],
            color=_COLOURS[i % len(_COLOURS)],
            label=f"robot {i}",
        )
    bottom.set_xlabel("step")
    bottom.set_ylabel(f"rate, {first_name} (bit/s/Hz)")
    bottom.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
