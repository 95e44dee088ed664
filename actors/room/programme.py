"""The single-robot rate-to-go programme on the room's grid: one recursion behind the rate-aware
planner's paths, the plan observation's move scores and the trajectory upper bound.

V_0 is given (0 at a robot's goal and -inf elsewhere for the planner: it must end there; 0
everywhere for the bound: any walk). Then V_s(c) = max over c's five moves (staying included) to
c' of C(c') + V_{s-1}(c'), where C is the single-robot capacity map (`best_single_capacity`,
-inf in obstacles) and a c' off the room is no move. Computed on the grid by shifted slices.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch

from risnoma.actors.room.geometry import MOVES


def rate_to_go(capacity: torch.Tensor, nx: int, ny: int, first: torch.Tensor, steps: int) -> Iterator[torch.Tensor]:
    """V_1, ..., V_steps of G programmes at once, one (G, nx ny) row at a time, from V_0 = `first`
    (G, nx ny); `capacity` (nx ny,) is C, cells numbered x-major as the geometry does. Every row
    is the same buffer, overwritten by the next: copy (or store) what you keep."""
    value = first.clone()
    g = value.shape[0]
    grid = capacity.to(value).reshape(nx, ny)
    pad = torch.full((g, nx + 2, ny + 2), -torch.inf, dtype=value.dtype, device=value.device)  # a ring: off the room
    inner, best = pad[:, 1:-1, 1:-1], value.view(g, nx, ny)
    for _ in range(steps):
        torch.add(best, grid, out=inner)  # what entering each cell is worth
        best.fill_(-torch.inf)
        for dx, dy in MOVES.tolist():
            torch.maximum(best, pad[:, 1 + dx : 1 + dx + nx, 1 + dy : 1 + dy + ny], out=best)
        yield value


__all__ = ["rate_to_go"]
