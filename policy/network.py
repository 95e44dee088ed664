"""The branching (dueling) Q-network and the greedy / epsilon-greedy policies built on it.

Network (after BDQ, Tavakoli et al. 2018): a shared MLP trunk, an optional state-value head V,
and one head per action branch d with n_d outputs. All branch heads are one linear layer with
sum(n_d) outputs: that is the same function as D separate heads, in one matmul.

Output. torchrl's `DQNLoss` with `action_space="mult_one_hot"` computes the chosen joint value as
`(action_value * one_hot_action).sum(-1)`, i.e. the sum over branches of each branch's chosen
entry, and its double-DQN target as the target net's per-branch values at the online per-branch
argmax, summed. So the network writes per-branch values q_d whose sum is the joint Q:

    dueling:  q_d(s, a_d) = V(s) / D + A_d(s, a_d) - mean_a' A_d(s, a')
              sum_d q_d(s, a_d) = V(s) + sum_d (A_d(s, a_d) - mean A_d)      (design.md)
    plain:    q_d(s, a_d) = the head's output; sum_d q_d is the joint Q.

Because the joint Q is a sum, the joint argmax is the per-branch argmax (what `QValueModule`'s
mult_one_hot path takes). The centring `A - mean A` is one matmul with a fixed matrix.

Cells (`[learner] cell_embedding`, off by default). With a width E > 0 and the room's cell grid,
each robot's current cell (read back from the observation's first 2X entries, positions divided by
the room's size) indexes one learned table of E numbers per floor cell, shared by the robots; the
X vectors join the observation at the trunk's input. The rate a cell gives, and the phases best
there, change faster from cell to cell than a small MLP on the coordinates follows (room.md: the
wavelength is below the cell); a table holds one free value per cell.

Masks. The network reads "action_mask" (per-branch masks concatenated in branch order) and sets
masked entries to `MASKED_VALUE`, so greedy acting, the double-DQN target argmax (the loss runs
the network on the "next" sub-tensordict, which carries ("next", "action_mask")) and the plain max
target all honour them. A branch with no allowed entry (should never happen) is treated as fully
allowed rather than producing a degenerate argmax.

Ties. `BranchGreedy` (the policy's argmax) takes exactly one entry per branch, the lowest of
tied ones; the explore policy (joint or per-branch, `make_explore_policy`) draws under the same
"allowed" mask, so every action is one valid choice per branch.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import MultiOneHot
from torchrl.modules import EGreedyModule, QValueModule

from risnoma.policy.actions import allowed
from risnoma.policy.config import EXPLORE_MODES, ExploreMode, LearnerConfig
from risnoma.policy.explore import BranchEGreedyModule

# Finite (not -inf / finfo.min) so that masked_value * 0 stays 0 and sums stay finite.
MASKED_VALUE = -1.0e9


def _block_matrices(nvec: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Return (membership [N, D], centring [N, N]) for branch sizes `nvec`, N = sum(nvec)."""
    n, d = sum(nvec), len(nvec)
    member = torch.zeros(n, d)
    start = 0
    for b, size in enumerate(nvec):
        member[start : start + size, b] = 1.0
        start += size
    mean = member @ (member / member.sum(0, keepdim=True)).T  # block-diagonal 1/n_d
    return member, torch.eye(n) - mean


class BranchingQNet(nn.Module):
    """Branching Q-network: `forward(observation, action_mask) -> per-branch action values`.

    Args:
        obs_dim: length of the observation vector.
        nvec: number of choices in each action branch, in branch order.
        hidden: widths of the shared trunk layers.
        dueling: with a V head and centred advantages (else plain per-branch Q heads).
        cells: (robots X, cells along x, cells along y) of the room, for `embed` > 0.
        embed: width of each floor cell's learned vector (0: none, the observation alone).
    """

    _centre: torch.Tensor  # buffers (register_buffer)
    _member: torch.Tensor

    def __init__(
        self,
        obs_dim: int,
        nvec: Sequence[int],
        hidden: Sequence[int] = (256, 256),
        dueling: bool = True,
        cells: tuple[int, int, int] | None = None,
        embed: int = 0,
    ) -> None:
        super().__init__()
        if obs_dim < 1 or not nvec or min(nvec) < 1:
            raise ValueError(f"bad network shape: obs_dim={obs_dim}, nvec={tuple(nvec)}")
        self.obs_dim, self.nvec, self.dueling = int(obs_dim), tuple(int(n) for n in nvec), bool(dueling)
        width = self.obs_dim
        self.cells: tuple[int, int, int] | None = None
        self.embed: nn.Embedding | None = None
        if embed > 0:
            if cells is None or min(cells) < 1 or 2 * cells[0] > self.obs_dim:
                raise ValueError(f"a cell embedding needs the room's (robots, nx, ny); got {cells}")
            self.cells = (int(cells[0]), int(cells[1]), int(cells[2]))
            self.embed = nn.Embedding(self.cells[1] * self.cells[2], int(embed))
            nn.init.normal_(self.embed.weight, std=0.1)
            width += self.cells[0] * int(embed)
        layers: list[nn.Module] = []
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        self.trunk = nn.Sequential(*layers)
        self.heads = nn.Linear(width, sum(self.nvec))
        self.value = nn.Linear(width, 1) if self.dueling else None
        member, centre = _block_matrices(self.nvec)
        self.register_buffer("_centre", centre, persistent=False)
        self.register_buffer("_member", member, persistent=False)

    def q_values(self, observation: torch.Tensor) -> torch.Tensor:
        """Unmasked per-branch values [..., sum(nvec)]; their per-branch picks sum to the joint Q."""
        z = self.trunk(self._with_cells(observation) if self.embed is not None else observation)
        out = self.heads(z)
        if self.value is not None:
            # V/D on every entry: summing one entry per branch gives V + sum_d (A_d - mean A_d).
            out = out @ self._centre + self.value(z) / len(self.nvec)
        return out

    def _with_cells(self, observation: torch.Tensor) -> torch.Tensor:
        """The observation and each robot's cell vector: [..., obs_dim + X E]."""
        assert self.embed is not None and self.cells is not None
        robots, nx, ny = self.cells
        pos = observation[..., : 2 * robots]
        # positions are cell centres / room size: (i + 0.5) / nx; floor(x nx) is i
        i = (pos[..., 0::2] * nx).floor().clamp(0, nx - 1).long()
        j = (pos[..., 1::2] * ny).floor().clamp(0, ny - 1).long()
        vectors = self.embed(i * ny + j).flatten(-2)
        return torch.cat([observation, vectors.to(observation.dtype)], dim=-1)

    def chosen_per_branch(self, values: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Each branch's entry of `values` [..., sum(nvec)] at the multi one-hot `action`: [..., D]
        (their sum is the joint Q)."""
        return (values * action.to(values.dtype)) @ self._member

    def forward(self, observation: torch.Tensor, action_mask: torch.Tensor) -> torch.Tensor:
        """Per-branch values with masked entries set to `MASKED_VALUE`, below every allowed one."""
        q = self.q_values(observation)
        # A branch with nothing allowed would make every entry tie; allow it all instead (what
        # `policy.actions.allowed` does, here in two matmuls instead of a loop over branches).
        mask = action_mask.to(torch.bool)
        dead = (mask.to(q.dtype) @ self._member) == 0  # [..., D]: branches with nothing allowed
        mask = mask | ((dead.to(q.dtype) @ self._member.T) > 0)
        # Allowed values are kept above MASKED_VALUE (a network of huge weights could go below it
        # and make a masked entry the argmax); no trained network comes near -5e8.
        return torch.where(mask, q.clamp(min=MASKED_VALUE / 2), torch.full_like(q, MASKED_VALUE))


class BranchArgmax:
    """Per-branch greedy choice as a multi one-hot: exactly one entry per branch, the lowest of
    tied ones (`torch.argmax` returns the first maximum). One pass for every branch: the values
    laid into a [..., D, max n_d] grid padded with -inf, one argmax, one scatter.

    Args:
        nvec: branch sizes in branch order.
    """

    def __init__(self, nvec: Sequence[int]) -> None:
        self.nvec = [int(n) for n in nvec]
        self.width = max(self.nvec)
        self._slots = torch.cat([torch.arange(n) + d * self.width for d, n in enumerate(self.nvec)])
        self._starts = torch.tensor([sum(self.nvec[:d]) for d in range(len(self.nvec))])

    def __call__(self, value: torch.Tensor) -> torch.Tensor:
        """value [..., sum(nvec)] -> long multi one-hot of the same shape."""
        if self._slots.device != value.device:
            self._slots, self._starts = self._slots.to(value.device), self._starts.to(value.device)
        grid = value.new_full((*value.shape[:-1], len(self.nvec) * self.width), float("-inf"))
        grid[..., self._slots] = value
        chosen = grid.view(*value.shape[:-1], len(self.nvec), self.width).argmax(-1) + self._starts
        return torch.zeros(value.shape, dtype=torch.long, device=value.device).scatter_(-1, chosen, 1)


class BranchGreedy(QValueModule):
    """torchrl's `QValueModule` on a multi one-hot space, with exactly one choice per branch.

    torchrl 0.14's `QValueModule._one_hot` marks every maximum (`value == value.max(...)`), so
    tied values (an all-zero network ties everything) give several ones in a branch, which the
    env cannot execute and `DQNLoss`'s double-DQN target sums. Here a tie goes to the lowest
    index (`torch.argmax` returns the first maximum), deterministically; nothing else changes.
    """

    @staticmethod
    def _one_hot(value: torch.Tensor) -> torch.Tensor:
        return nn.functional.one_hot(value.argmax(-1), value.shape[-1]).to(torch.long)

    def _mult_one_hot(self, value: torch.Tensor, support: torch.Tensor | None = None) -> torch.Tensor:
        """`BranchArgmax` of every branch at once (torchrl loops over the branches: 3 ops each)."""
        if getattr(self, "_argmax", None) is None:
            self._argmax = BranchArgmax(self.var_nums)
        return self._argmax(value)


def build_network(
    cfg: LearnerConfig, obs_dim: int, nvec: Sequence[int], cells: tuple[int, int, int] | None = None
) -> BranchingQNet:
    """The network `cfg` names, for a room of `obs_dim`, `nvec` and `cells` (`RoomConfig.cells`):
    the one function the learner and the actors build it with, so their weights always fit."""
    return BranchingQNet(obs_dim, nvec, cfg.hidden, dueling=cfg.dueling, cells=cells, embed=cfg.cell_embedding)


def make_q_policy(net: BranchingQNet, spec: MultiOneHot | None = None) -> TensorDictSequential:
    """Greedy masked policy: reads "observation", "action_mask"; writes "action_value", "action"
    (multi one-hot, long) and "chosen_action_value". This is the value network `DQNLoss` trains."""
    spec = spec if spec is not None else MultiOneHot(net.nvec)
    values = TensorDictModule(net, in_keys=["observation", "action_mask"], out_keys=["action_value"])
    qvalue = BranchGreedy(action_space="mult_one_hot", var_nums=list(net.nvec), spec=spec)
    return TensorDictSequential(values, qvalue)


def make_explore_policy(
    q_policy: TensorDictSequential,
    spec: MultiOneHot,
    eps_init: float = 1.0,
    eps_end: float = 0.05,
    annealing_num_steps: int = 10_000,
    mode: ExploreMode = "joint",
) -> tuple[TensorDictSequential, EGreedyModule | BranchEGreedyModule]:
    """Epsilon-greedy on top of `q_policy`, drawing under "explore_mask": the mask with a fully
    masked branch opened (as the network treats it; `spec.rand()` cannot draw from a branch with
    nothing allowed).

    mode "joint": with probability eps the whole joint action is replaced by one drawn uniformly
    over the masked choices of every branch (torchrl's `EGreedyModule` with `action_mask_key`,
    which calls `spec.update_mask` before `spec.rand()`). mode "branch": each branch on its own,
    with probability eps, is re-drawn uniformly among its allowed entries, the others keeping
    their greedy choice (`policy.explore.BranchEGreedyModule`).

    Returns the policy and the exploration module (its `eps` buffer; `.step(frames)` anneals it).
    """
    if mode not in EXPLORE_MODES:
        raise ValueError(f"explore mode must be one of {', '.join(map(repr, EXPLORE_MODES))}; got {mode!r}")
    kwargs: dict[str, Any] = dict(
        eps_init=eps_init,
        eps_end=eps_end,
        annealing_num_steps=max(1, int(annealing_num_steps)),
        action_key="action",
        action_mask_key="explore_mask",
    )
    egreedy: EGreedyModule | BranchEGreedyModule
    if mode == "joint":
        egreedy = EGreedyModule(spec=spec.clone(), **kwargs)
    else:
        egreedy = BranchEGreedyModule(spec.clone(), device=spec.device, **kwargs)
    nvec = list(spec.nvec)
    opened = TensorDictModule(lambda mask: allowed(mask, nvec), in_keys=["action_mask"], out_keys=["explore_mask"])
    return TensorDictSequential(q_policy, opened, egreedy), egreedy
