"""The rate-to-go programme (`programme.rate_to_go`) against every walk, enumerated on a small grid."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from risnoma.actors.room.geometry import MOVES
from risnoma.actors.room.programme import rate_to_go

NX, NY = 3, 4
OBSTACLE = 1 * NY + 2  # cell (1, 2)


def _every_walk(capacity: np.ndarray, first: np.ndarray, steps: int) -> np.ndarray:
    """max over walks of `steps` moves (stays included) from each cell over free cells in the room of
    the capacities entered plus `first` at the walk's end; -inf where there is none."""
    best = np.full(NX * NY, -np.inf)
    for start in range(NX * NY):
        for walk in itertools.product(range(len(MOVES)), repeat=steps):
            x, y, total = divmod(start, NY) + (0.0,)
            for m in walk:
                x, y = x + int(MOVES[m][0]), y + int(MOVES[m][1])
                if not (0 <= x < NX and 0 <= y < NY) or not np.isfinite(capacity[x * NY + y]):
                    break
                total += capacity[x * NY + y]
            else:
                best[start] = max(best[start], total + first[x * NY + y])
    return best


@pytest.mark.parametrize("goal", [None, 0, 11])
def test_rate_to_go_is_the_best_walk(goal: int | None) -> None:
    rng = np.random.default_rng(3)
    capacity = rng.uniform(0.0, 5.0, NX * NY)
    capacity[OBSTACLE] = -np.inf
    first = np.zeros(NX * NY) if goal is None else np.where(np.arange(NX * NY) == goal, 0.0, -np.inf)
    start = torch.as_tensor(first).unsqueeze(0)
    rows = [v[0].clone() for v in rate_to_go(torch.as_tensor(capacity), NX, NY, start, 3)]
    assert len(rows) == 3
    for s, row in enumerate(rows, 1):
        np.testing.assert_allclose(row.numpy(), _every_walk(capacity, first, s))
    assert start[0].tolist() == first.tolist()  # V_0 is not written to


def test_rate_to_go_runs_many_programmes_at_once() -> None:
    capacity = torch.rand(NX * NY, dtype=torch.float64)
    first = torch.full((NX * NY, NX * NY), -torch.inf, dtype=torch.float64).fill_diagonal_(0.0)  # one per goal
    together = [v.clone() for v in rate_to_go(capacity, NX, NY, first, 4)]
    for goal in (0, 5, 11):
        alone = [v[0].clone() for v in rate_to_go(capacity, NX, NY, first[goal : goal + 1], 4)]
        for a, b in zip(alone, together, strict=True):
            assert torch.equal(a, b[goal])
