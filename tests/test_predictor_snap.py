"""Snapped endpoints are free cells inside their bands, robots at least 2 cells apart."""

from __future__ import annotations

import numpy as np
import pytest

from risnoma.predictor.endpoints import endpoints_to_tensordict, make_endpoints
from risnoma.predictor.snap import band_mask, check, snap, snap_cells, snap_for_room

CELL = 0.1
START = ((1.0, 7.0), (5.0, 6.0))
GOAL = ((1.1, 6.9), (0.0, 1.0))
# room.md section 1: (x0, x1, y0, y1) of the pillars, parterres and fountain.
OBSTACLES = [
    (1, 2, 1.5, 2.5),
    (1, 2, 3.5, 4.5),
    (6, 7, 1.5, 2.5),
    (6, 7, 3.5, 4.5),
    (2, 3, 2.5, 3.5),
    (5, 6, 2.5, 3.5),
    (3.25, 4.75, 2.25, 3.75),
]


def free_mask(extra: list[tuple[float, float, float, float]] = ()) -> np.ndarray:
    """The room's free cells (80 x 60), built from room.md's obstacle list (plus extra boxes)."""
    x = (np.arange(80) + 0.5) * CELL
    y = (np.arange(60) + 0.5) * CELL
    free = np.ones((80, 60), dtype=bool)
    for x0, x1, y0, y1 in [*OBSTACLES, *extra]:
        free &= ~(((x >= x0 - 1e-9) & (x <= x1 + 1e-9))[:, None] & ((y >= y0 - 1e-9) & (y <= y1 + 1e-9))[None, :])
    return free


def test_band_mask_edges() -> None:
    start = band_mask((80, 60), CELL, START, closed_top=False)
    goal = band_mask((80, 60), CELL, GOAL, closed_top=True)
    assert start.sum() == 60 * 10 and goal.sum() == 58 * 10
    assert start[10, 50] and start[69, 59] and not start[9, 50] and not start[10, 49]
    assert goal[11, 0] and goal[68, 9] and not goal[10, 0] and not goal[11, 10]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_snapped_endpoints_free_in_band_and_apart(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # Predictions anywhere in and around the bands, with robots deliberately crowded together.
    centre = rng.uniform([0.5, 4.5, 0.5, -0.5], [7.5, 6.5, 7.5, 1.5], size=(40, 1, 4))
    sets = centre + rng.normal(0, 0.05, size=(40, 3, 4))
    free = free_mask(extra=[(3.0, 4.0, 5.0, 5.55), (2.0, 2.6, 0.0, 0.6)])  # obstacles inside the bands
    cells = snap_cells(sets, free, CELL, START, GOAL)
    assert check(cells, free, CELL, START, GOAL) == []
    metres = snap(sets, free, CELL, START, GOAL)
    np.testing.assert_allclose(metres, (cells + 0.5) * CELL)


def test_snap_moves_a_robot_only_as_far_as_needed() -> None:
    sets = np.array([[[3.05, 5.45, 3.05, 0.45], [3.05, 5.45, 5.05, 0.45]]])  # both starts on one cell
    cells = snap_cells(sets, free_mask(), CELL, START, GOAL)
    assert tuple(cells[0, 0, :2]) == (30, 54)
    assert np.abs(cells[0, 1, :2] - cells[0, 0, :2]).max() == 2  # the nearest allowed cell
    assert tuple(cells[0, 1, 2:]) == (50, 4)  # the goal was fine: untouched


def test_snap_into_band_from_outside() -> None:
    cells = snap_cells(np.array([[[0.0, 9.0, 8.0, -3.0]]]), free_mask(), CELL, START, GOAL)
    assert tuple(cells[0, 0]) == (10, 59, 68, 0)


def test_snap_fails_clearly_when_the_band_is_too_small() -> None:
    narrow = ((1.0, 1.2), (5.0, 5.1))
    with pytest.raises(ValueError, match="no free cell left"):
        snap_cells(np.full((1, 3, 4), 1.05), free_mask(), CELL, narrow, GOAL)


def test_snap_for_room_matches_plain_arguments() -> None:
    pytest.importorskip("actors.room")
    sets = np.random.default_rng(0).uniform([1, 5, 1.1, 0], [7, 6, 6.9, 1], size=(5, 3, 4))
    np.testing.assert_allclose(snap_for_room(sets), snap(sets, free_mask(), CELL, START, GOAL))


def test_endpoints_message_to_tensordict() -> None:
    sets = snap(
        np.array([[[3.0, 5.5, 3.0, 0.5], [5.0, 5.5, 5.0, 0.5], [6.0, 5.2, 2.0, 0.2]]]), free_mask(), CELL, START, GOAL
    )
    msg = make_endpoints(sets, {"rmse": np.float64(0.1), "bad": float("nan")})
    assert msg.report == {"rmse": 0.1, "bad": None}
    td = endpoints_to_tensordict(msg, CELL)
    assert td.batch_size == (1,)
    assert td["start"].shape == (1, 3, 2) and td["goal_cell"].dtype.is_floating_point is False
    np.testing.assert_array_equal(td["start_cell"].numpy(), np.round(sets[..., :2] / CELL - 0.5))
