"""Snap predicted endpoint pairs to free cells inside the bands, robots apart (predictor.md).

Every predicted start (goal) goes to the nearest cell centre that is free, inside the start (goal)
band, and at Chebyshev distance >= ``min_separation`` cells from the robots already placed at that
end; robots are placed in index order, so a robot too close to an earlier one moves to the nearest
cell that satisfies the rule. The core takes the free mask and bands as plain arguments;
``snap_for_room`` reads them from the simulator's ``RoomConfig``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from risnoma.policy.room_config import RoomConfig

Band = tuple[tuple[float, float], tuple[float, float]]
_EPS = 1e-9


def band_mask(shape: tuple[int, int], cell: float, band: Band, closed_top: bool) -> np.ndarray:
    """Cells whose centres lie in a band: x in [x0, x1], y in [y0, y1) (start) or (y0, y1] (goal).

    Args:
        shape: (nx, ny) cells, indexed [ix, iy].
        cell: side of a cell, m; centres at ((ix + 0.5) cell, (iy + 0.5) cell).
        band: ((x0, x1), (y0, y1)) in metres.
        closed_top: True for the goal band's (y0, y1], False for the start band's [y0, y1).
    """
    (x0, x1), (y0, y1) = band
    x = (np.arange(shape[0]) + 0.5) * cell
    y = (np.arange(shape[1]) + 0.5) * cell
    in_x = (x >= x0 - _EPS) & (x <= x1 + _EPS)
    in_y = ((y > y0 + _EPS) & (y <= y1 + _EPS)) if closed_top else ((y >= y0 - _EPS) & (y < y1 - _EPS))
    return in_x[:, None] & in_y[None, :]


def _place(points: np.ndarray, allowed: np.ndarray, cell: float, min_separation: int) -> np.ndarray:
    """Greedy placement of (X, 2) points on allowed cells; returns (X, 2) cell indices."""
    nx, ny = allowed.shape
    centres_x = (np.arange(nx) + 0.5) * cell
    centres_y = (np.arange(ny) + 0.5) * cell
    dist = (centres_x[:, None, None] - points[None, None, :, 0]) ** 2 + (
        centres_y[None, :, None] - points[None, None, :, 1]
    ) ** 2  # (nx, ny, X)
    ix_grid, iy_grid = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    ok = allowed.copy()
    cells = np.empty((len(points), 2), dtype=np.int64)
    for robot in range(len(points)):
        if not ok.any():
            raise ValueError(
                f"no free cell left in the band for robot {robot} at >= {min_separation} cells from the others"
            )
        flat = np.argmin(np.where(ok, dist[:, :, robot], np.inf))
        ix, iy = divmod(int(flat), ny)
        cells[robot] = ix, iy
        near = (np.abs(ix_grid - ix) < min_separation) & (np.abs(iy_grid - iy) < min_separation)
        ok &= ~near
    return cells


def snap_cells(
    sets: np.ndarray,
    free: np.ndarray,
    cell: float,
    start_band: Band,
    goal_band: Band,
    min_separation: int = 2,
) -> np.ndarray:
    """Snap (S, X, 4) predicted pairs in metres to cell indices (S, X, 4): (ix0, iy0, ix1, iy1).

    Args:
        sets: S candidate sets of X robots' (x_start, y_start, x_goal, y_goal), metres.
        free: (nx, ny) bool, True where a robot may stand.
        cell: side of a cell, m.
        start_band, goal_band: ((x0, x1), (y0, y1)) in metres; see ``band_mask``.
        min_separation: least Chebyshev distance in cells between two robots at each end.

    Raises:
        ValueError: a band holds too few free, separated cells for X robots.
    """
    sets = np.asarray(sets, dtype=np.float64)
    if sets.ndim != 3 or sets.shape[-1] != 4:
        raise ValueError(f"endpoint sets must have shape (S, X, 4), got {sets.shape}")
    free = np.asarray(free, dtype=bool)
    start_ok = free & band_mask(free.shape, cell, start_band, closed_top=False)
    goal_ok = free & band_mask(free.shape, cell, goal_band, closed_top=True)
    out = np.empty(sets.shape, dtype=np.int64)
    for s, pairs in enumerate(sets):
        out[s, :, 0:2] = _place(pairs[:, 0:2], start_ok, cell, min_separation)
        out[s, :, 2:4] = _place(pairs[:, 2:4], goal_ok, cell, min_separation)
    return out


def cell_centres(cells: np.ndarray, cell: float) -> np.ndarray:
    """Cell indices (..., 4) to the metres of their centres, (ix + 0.5) cell."""
    return (np.asarray(cells, dtype=np.float64) + 0.5) * cell


def snap(
    sets: np.ndarray, free: np.ndarray, cell: float, start_band: Band, goal_band: Band, min_separation: int = 2
) -> np.ndarray:
    """Snap (S, X, 4) pairs in metres to the centres (metres) of free, separated cells in the bands."""
    return cell_centres(snap_cells(sets, free, cell, start_band, goal_band, min_separation), cell)


def snap_for_room(sets: np.ndarray, cfg: RoomConfig | None = None) -> np.ndarray:
    """``snap`` with the free cells, cell, bands and separation of the room's configuration."""
    from risnoma.policy.room_config import RoomConfig

    cfg = cfg or RoomConfig()
    return snap(sets, cfg.free_cells(), cfg.cell, cfg.start_band, cfg.goal_band, getattr(cfg, "min_separation", 2))


def check(
    cells: np.ndarray, free: np.ndarray, cell: float, start_band: Band, goal_band: Band, min_separation: int = 2
) -> list[str]:
    """Every broken rule of snapped (S, X, 4) cell indices, as readable lines (empty: all good)."""
    problems = []
    start_ok = free & band_mask(free.shape, cell, start_band, closed_top=False)
    goal_ok = free & band_mask(free.shape, cell, goal_band, closed_top=True)
    for s, pairs in enumerate(np.asarray(cells)):
        for end, ok, cols in (("start", start_ok, slice(0, 2)), ("goal", goal_ok, slice(2, 4))):
            ends = pairs[:, cols]
            for i, (ix, iy) in enumerate(ends):
                if not (0 <= ix < free.shape[0] and 0 <= iy < free.shape[1] and ok[ix, iy]):
                    problems.append(f"set {s} robot {i}: {end} cell ({ix}, {iy}) not free in its band")
            for i in range(len(ends)):
                for j in range(i + 1, len(ends)):
                    if np.abs(ends[i] - ends[j]).max() < min_separation:
                        problems.append(f"set {s}: robots {i} and {j} {end}s closer than {min_separation} cells")
    return problems
