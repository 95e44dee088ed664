"""The room's action format: exactly one choice per branch (room.md section 7).

An action is a multi one-hot [..., sum(nvec)] (what the env, torchrl's `MultiOneHot` spec and
`DQNLoss` use) or, on the wire, branch indices [..., D]. Both conversions check what they are
given and name the branch that is wrong: a multi one-hot with two ones in a branch (what tied
Q-values give through torchrl's `QValueModule`) is an error, not an index nobody chose.

Branch order: M phase branches, X move branches, X power branches (`RoomConfig.nvec`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

# Moves in action order (room.md section 6): right, left, stay, up, down, as (dx, dy) in cells.
MOVES: tuple[tuple[int, int], ...] = ((1, 0), (-1, 0), (0, 0), (0, 1), (0, -1))
STAY = MOVES.index((0, 0))


def resolved_moves(values: torch.Tensor, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Moves [..., X] by each robot's move values `values` [..., X, 5] (-inf: not allowed) and the
    cells `targets` [..., X, 5] they enter, conflicts resolved as the rate-aware planner resolves its
    own: robots in index order, each taking its best move (the lowest of tied ones) whose cell no
    earlier robot's chosen move enters this step, or, with none left, its best one (the env refuses
    it); and the cells [..., X] the chosen moves enter."""
    moves: list[torch.Tensor] = []
    entered: list[torch.Tensor] = []
    for i in range(values.shape[-2]):
        own, cells = values[..., i, :], targets[..., i, :]
        free = own
        for taken in entered:
            free = free.masked_fill(cells == taken.unsqueeze(-1), float("-inf"))
        pick = torch.where(torch.isinf(free).all(-1), own.argmax(-1), free.argmax(-1))
        moves.append(pick)
        entered.append(cells.gather(-1, pick.unsqueeze(-1)).squeeze(-1))
    return torch.stack(moves, -1), torch.stack(entered, -1)


class ActionError(ValueError):
    """An action that is not one valid choice per branch."""


def branch_names(n_sub: int, robots: int) -> list[str]:
    """Readable names of the branches in action order: phase of sub-surface m, move and power of robot x."""
    return (
        [f"phase of sub-surface {m}" for m in range(n_sub)]
        + [f"move of robot {x}" for x in range(robots)]
        + [f"power of robot {x}" for x in range(robots)]
    )


def _name(names: Sequence[str] | None, d: int) -> str:
    return f"branch {d} ({names[d]})" if names is not None and d < len(names) else f"branch {d}"


def indices_from_one_hot(action: torch.Tensor, nvec: Sequence[int], names: Sequence[str] | None = None) -> torch.Tensor:
    """Multi one-hot [..., sum(nvec)] -> branch indices [..., D] (long).

    Raises:
        ActionError: the action's width is not sum(nvec), an entry is not 0 or 1, or a branch
            holds no choice or several (naming the branch and how many rows).
    """
    nvec = [int(n) for n in nvec]
    if action.shape[-1] != sum(nvec):
        raise ActionError(f"action has {action.shape[-1]} entries, the branches {nvec} need {sum(nvec)}")
    a = action.to(torch.long)
    if bool(((a != 0) & (a != 1)).any()):
        raise ActionError("action entries must be 0 or 1 (a multi one-hot)")
    out = []
    for d, part in enumerate(a.split(nvec, -1)):
        count = part.sum(-1)
        bad = count != 1
        if bool(bad.any()):
            worst = int(count[bad].flatten()[0])
            raise ActionError(
                f"{_name(names, d)}: {int(bad.sum())} row(s) choose {worst} of its {nvec[d]} "
                f"entries; an action takes exactly one choice per branch"
            )
        out.append(part.argmax(-1))
    return torch.stack(out, -1)


def one_hot_from_indices(index: torch.Tensor, nvec: Sequence[int], names: Sequence[str] | None = None) -> torch.Tensor:
    """Branch indices [..., D] -> multi one-hot [..., sum(nvec)] (long).

    Raises:
        ActionError: not D indices, or an index outside 0 .. n_d - 1 (naming the branch).
    """
    nvec = [int(n) for n in nvec]
    if index.shape[-1] != len(nvec):
        raise ActionError(f"action has {index.shape[-1]} branch indices, expected {len(nvec)}")
    index = index.to(torch.long)
    for d, n in enumerate(nvec):
        col = index[..., d]
        bad = (col < 0) | (col >= n)
        if bool(bad.any()):
            raise ActionError(f"{_name(names, d)}: index {int(col[bad].flatten()[0])} outside 0 .. {n - 1}")
    return torch.cat([F.one_hot(index[..., d], n) for d, n in enumerate(nvec)], -1)


def allowed(mask: torch.Tensor, nvec: Sequence[int]) -> torch.Tensor:
    """The mask a policy chooses under: a branch with nothing allowed counts as fully allowed
    (the env refuses a bad move by its rules; no choice at all is not an action)."""
    parts = []
    for part in mask.to(torch.bool).split([int(n) for n in nvec], -1):
        parts.append(part | ~part.any(-1, keepdim=True))
    return torch.cat(parts, -1)


__all__ = ["MOVES", "ActionError", "branch_names", "indices_from_one_hot", "one_hot_from_indices", "allowed"]
