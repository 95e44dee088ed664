"""Pictures of the room: `room_map` (the first picture a user looks at) and `draw_room` for others."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402
from matplotlib.patches import Patch, Rectangle  # noqa: E402

from risnoma.actors.room.model import RoomModel  # noqa: E402
from risnoma.actors.room.policies import codebook  # noqa: E402
from risnoma.policy.room_config import RoomConfig  # noqa: E402


def draw_room(ax, config: RoomConfig, bands: bool = True) -> None:
    """Obstacles (shaded by height), AP, RIS and the start/goal bands on a top view."""
    for x0, x1, y0, y1, h in config.obstacles:
        tall = h >= config.ceiling - 1e-9
        ax.add_patch(
            Rectangle(
                (x0, y0), x1 - x0, y1 - y0, facecolor="0.25" if tall else "0.55", edgecolor="black", lw=0.8, zorder=3
            )
        )
        # The RIS bar is drawn over the box it hangs above: its label then goes to the bottom edge.
        under_ris = x0 <= config.ris[0] <= x1 and y0 <= config.ris[1] <= y1
        ax.text(
            (x0 + x1) / 2,
            y0 + 0.08 if under_ris else (y0 + y1) / 2,
            f"{h:g} m",
            ha="center",
            va="bottom" if under_ris else "center",
            fontsize=7,
            color="white",
            zorder=4,
        )
    if bands:
        for band, colour, label in (
            (config.start_band, "tab:green", "start band"),
            (config.goal_band, "tab:red", "goal band"),
        ):
            (x0, x1), (y0, y1) = band
            ax.add_patch(
                Rectangle(
                    (x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor=colour, lw=1.6, ls="--", zorder=5, label=label
                )
            )
    ax.plot(
        config.ap[0],
        config.ap[1],
        marker="^",
        ms=12,
        color="tab:blue",
        mec="black",
        zorder=6,
        clip_on=False,
        label=f"AP (z = {config.ap[2]:g} m)",
    )
    half = config.n_sub * config.sub_elements * config.wavelength / 4
    ax.plot(
        [config.ris[0] - half, config.ris[0] + half],
        [config.ris[1]] * 2,
        color="tab:purple",
        lw=5,
        zorder=6,
        label=f"RIS (K = {config.elements}, ceiling)",
    )
    ax.set_xlim(0, config.room_x)
    ax.set_ylim(0, config.room_y)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def best_single_rates(config: RoomConfig, chunk: int = 400) -> np.ndarray:
    """Per cell: the rate of one robot alone with all the power and the best phase codebook entry.

    Exhaustive over the codebook where it is small (M <= 4, B0 <= 3), else per-sub-surface
    alignment with the direct path. Returns (nx, ny), bit/s/Hz; NaN in obstacles.
    """
    model = RoomModel(config, dtype=torch.float32)
    n = model.geometry.n_cells
    if config.ris_enabled and config.phase_mode == "learned" and config.n_sub <= 4 and config.bits <= 3:
        book = model.phasors[codebook(config.n_phases, config.n_sub)]  # (P, M)
        gains = torch.empty(n)
        for s in range(0, n, chunk):
            h = model.cascade[s : s + chunk] @ book.T + model.direct[s : s + chunk, None]
            gains[s : s + chunk] = (h.abs() ** 2).max(1).values + model.nlos[s : s + chunk]
    elif config.ris_enabled and config.phase_mode == "learned":
        angle = torch.angle(model.direct)[:, None] - torch.angle(model.cascade)
        idx = torch.round(angle / (2 * np.pi / config.n_phases)).long() % config.n_phases
        h = (model.cascade * model.phasors[idx]).sum(1) + model.direct
        gains = h.abs() ** 2 + model.nlos
    else:
        h = model.cascade.sum(1) + model.direct  # fixed phases (all zero) or no RIS
        gains = h.abs() ** 2 + model.nlos
    rates = torch.log2(1 + config.power_w * gains / config.noise_w).numpy()
    grid = rates.reshape(model.geometry.nx, model.geometry.ny)
    return np.where(model.geometry.free, grid, np.nan)


def room_map(config: RoomConfig, out: str | Path) -> Path:
    """Write the room map PNG: best single-robot rate heat map, blind zones, obstacles, AP, RIS, bands."""
    model = RoomModel(config)
    geo = model.geometry
    rates = best_single_rates(config)
    fig, ax = plt.subplots(figsize=(10, 7.8), constrained_layout=True)
    extent = (0, config.room_x, 0, config.room_y)
    finite = rates[np.isfinite(rates)]
    norm = LogNorm(vmin=max(float(finite.min()), 1e-4), vmax=float(finite.max()))
    cmap = plt.get_cmap("viridis").copy()
    cmap.set_bad("0.55")  # cells no robot can enter, as the obstacles are drawn (white read like a blind-zone edge)
    im = ax.imshow(rates.T, origin="lower", extent=extent, cmap=cmap, norm=norm, interpolation="nearest", zorder=1)
    blind = model.tables.blocked_ap.reshape(geo.nx, geo.ny) & geo.free
    ax.contourf(
        geo.xy[..., 0],
        geo.xy[..., 1],
        blind.astype(float),
        levels=[0.5, 1.5],
        colors="none",
        hatches=["////"],
        zorder=2,
    )
    # The edge only between blind and seen free cells: obstacle cells are NaN, so no line runs along an
    # obstacle's side (a white frame around the fountain read like a blind-zone edge).
    ax.contour(
        geo.xy[..., 0],
        geo.xy[..., 1],
        np.where(geo.free, blind.astype(float), np.nan),
        levels=[0.5],
        colors="white",
        linewidths=0.7,
        zorder=2,
    )
    draw_room(ax, config)
    ax.set_xlim(-0.3, config.room_x + 0.05)  # room for the AP marker at the corner, whole
    ax.set_ylim(-0.3, config.room_y + 0.05)
    fig.colorbar(im, ax=ax, shrink=0.85, label="best single-robot rate (bit/s/Hz, log scale): all power, best phases")
    ax.set_title(
        f"{config.scheme}: K = {config.elements} elements, B0 = {config.bits} bits, "
        f"P = {config.power_dbm:g} dBm; blind zone {blind.sum() / geo.free.sum():.0%} of free cells"
    )
    # Outside the axes, so it hides none of the room (the start band reaches its top-left corner).
    handles, labels = ax.get_legend_handles_labels()
    handles.append(Patch(facecolor="0.75", edgecolor="black", hatch="////", lw=0.7))
    labels.append("AP blind zone (hatched, white edge): AP-robot link blocked")
    fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=8)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


__all__ = ["draw_room", "room_map", "best_single_rates"]
