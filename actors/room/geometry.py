"""Geometry of the room: cells, free cells, geodesic distances and link blockage (room.md 1-2)."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import shortest_path

from risnoma.policy import actions
from risnoma.policy.room_config import Band, RoomConfig, in_band

# Moves in action order (room.md section 6): right, left, stay, up, down.
MOVES = np.array(actions.MOVES, dtype=np.int64)
STAY = actions.STAY
UNREACHABLE = 1 << 20


def segment_blocked(p: np.ndarray, q: np.ndarray, boxes: np.ndarray, eps: float = 1e-9) -> bool:
    """True when the segment p-q passes through the inside of any box (3-D slab test).

    Args:
        p, q: end points, shape (3,).
        boxes: shape (n, 6): x0, x1, y0, y1, z0, z1.
    Touching a face, an edge or a corner does not block: the overlap must have positive length.
    """
    return bool(segments_blocked(p[None], q[None], boxes, eps)[0])


def segments_blocked(p: np.ndarray, q: np.ndarray, boxes: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """Vectorised `segment_blocked` over n segments: p, q of shape (n, 3); returns (n,) bool."""
    if len(boxes) == 0:
        return np.zeros(len(p), dtype=bool)
    d = q - p  # (n, 3)
    lo = boxes[:, 0::2]  # (b, 3)
    hi = boxes[:, 1::2]
    t_enter = np.zeros((len(p), len(boxes)))
    t_exit = np.ones((len(p), len(boxes)))
    for axis in range(3):
        da = d[:, axis : axis + 1]
        pa = p[:, axis : axis + 1]
        parallel = np.abs(da) < 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = (lo[None, :, axis] - pa) / da
            t1 = (hi[None, :, axis] - pa) / da
        t_lo = np.where(parallel, -np.inf, np.minimum(t0, t1))
        t_hi = np.where(parallel, np.inf, np.maximum(t0, t1))
        # A segment parallel to a slab is inside it only strictly between its faces.
        outside = parallel & ~((pa > lo[None, :, axis] + eps) & (pa < hi[None, :, axis] - eps))
        t_enter = np.maximum(t_enter, t_lo)
        t_exit = np.where(outside, -np.inf, np.minimum(t_exit, t_hi))
    length = np.linalg.norm(d, axis=1, keepdims=True)
    return ((t_exit - t_enter) * length > eps).any(axis=1)


_GEODESIC_CACHE: dict[tuple, np.ndarray] = {}


def _wavefront(free: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """4-neighbour BFS distances from each goal (flat index) over the free cells: (G, nx * ny) int64,
    UNREACHABLE where no path of free cells leads (obstacle cells included).

    scipy's breadth-first shortest paths (`csgraph.shortest_path`, unweighted) on the grid graph of
    free cells: 0.1 s for the default room's 580 goal cells, where a numpy wavefront took 0.9 s in
    every process that built a room (statsmodels already brings scipy).
    """
    nx, ny = free.shape
    cell = np.arange(nx * ny).reshape(nx, ny)
    right = free[:-1, :] & free[1:, :]  # free neighbours along x, then along y
    up = free[:, :-1] & free[:, 1:]
    a = np.concatenate([cell[:-1, :][right], cell[:, :-1][up]])
    b = np.concatenate([cell[1:, :][right], cell[:, 1:][up]])
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(nx * ny, nx * ny)).tocsr()
    dist = shortest_path(graph, directed=False, unweighted=True, indices=np.asarray(goals, dtype=np.int64))
    return np.where(np.isfinite(dist), dist, UNREACHABLE).astype(np.int64).reshape(len(goals), nx * ny)


class Geometry:
    """Cells of the room, which are free, and distances between them.

    Cells are indexed [ix, iy] with centres ((ix + 0.5) cell, (iy + 0.5) cell); the flat index is
    ix * ny + iy.
    """

    def __init__(self, config: RoomConfig) -> None:
        self.config = config
        self.nx, self.ny = config.grid
        self.n_cells = self.nx * self.ny
        ix, iy = np.meshgrid(np.arange(self.nx), np.arange(self.ny), indexing="ij")
        self.xy = config.cell_centres()  # (nx, ny, 2)
        self.boxes = np.array([(b[0], b[1], b[2], b[3], 0.0, b[4]) for b in config.obstacles]).reshape(-1, 6)
        self.free = config.free_cells()
        self.start_cells = self._band_cells(config.start_band, closed_top=False)
        self.goal_cells = self._band_cells(config.goal_band, closed_top=True)
        # Neighbour table: flat cell -> flat target cell per move, -1 when outside the room.
        tx = ix[..., None] + MOVES[:, 0]
        ty = iy[..., None] + MOVES[:, 1]
        inside_room = (tx >= 0) & (tx < self.nx) & (ty >= 0) & (ty < self.ny)
        self.neighbours = np.where(inside_room, tx * self.ny + ty, -1).reshape(self.n_cells, len(MOVES))
        self._distance_cache: dict[int, np.ndarray] = {}

    # ---- cells ------------------------------------------------------------------------
    def _band_cells(self, band: Band, closed_top: bool) -> np.ndarray:
        flat = [
            ix * self.ny + iy
            for ix in range(self.nx)
            for iy in range(self.ny)
            if self.free[ix, iy] and in_band(band, self.xy[ix, iy, 0], self.xy[ix, iy, 1], closed_top=closed_top)
        ]
        return np.array(flat, dtype=np.int64)

    def cell_of(self, x: float, y: float) -> int:
        """Flat index of the cell containing (x, y); ValueError outside the room or in an obstacle."""
        c = self.config
        if not (0 <= x < c.room_x and 0 <= y < c.room_y):
            raise ValueError(f"position ({x}, {y}) is outside the room [0, {c.room_x}) x [0, {c.room_y})")
        ix, iy = int(x / c.cell), int(y / c.cell)
        if not self.free[ix, iy]:
            raise ValueError(f"position ({x}, {y}) is inside an obstacle")
        return ix * self.ny + iy

    def centre(self, flat: np.ndarray | int) -> np.ndarray:
        """Cell centre(s) (x, y) of flat index(es)."""
        flat = np.asarray(flat)
        return self.xy.reshape(-1, 2)[flat]

    # ---- distances --------------------------------------------------------------------
    def geodesic(self, goal: int) -> np.ndarray:
        """4-neighbour obstacle-aware distance, in cells, from every cell to `goal` (flat, int64).

        Obstacle cells and unreachable cells get UNREACHABLE. Results are cached per goal.
        """
        if goal not in self._distance_cache:
            self._distance_cache[goal] = _wavefront(self.free, np.array([goal]))[0]
        return self._distance_cache[goal]

    def all_geodesics(self) -> np.ndarray:
        """Distance maps from every goal-band cell: (n_goal_cells, n_cells), row k for goal_cells[k].

        One breadth-first search per goal on the grid graph (`_wavefront`, as `geodesic` for one
        goal); cached per room layout, since every env of a process needs the same maps.
        """
        key = (self.nx, self.ny, self.boxes.tobytes(), self.goal_cells.tobytes())
        if key not in _GEODESIC_CACHE:
            _GEODESIC_CACHE[key] = _wavefront(self.free, self.goal_cells)
        return _GEODESIC_CACHE[key]

    # ---- blockage ---------------------------------------------------------------------
    def robot_points(self) -> np.ndarray:
        """3-D antenna positions of a robot at every cell centre: (n_cells, 3)."""
        xy = self.xy.reshape(-1, 2)
        return np.concatenate([xy, np.full((len(xy), 1), self.config.robot_height)], axis=1)

    def blocked_from(self, point: tuple[float, float, float]) -> np.ndarray:
        """Per cell: is the link between `point` and a robot at that cell blocked? (n_cells,) bool."""
        robots = self.robot_points()
        return segments_blocked(np.broadcast_to(np.asarray(point, float), robots.shape), robots, self.boxes)


__all__ = ["Geometry", "MOVES", "STAY", "UNREACHABLE", "segment_blocked", "segments_blocked"]
