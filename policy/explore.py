"""Per-branch epsilon-greedy: each action branch explores on its own.

torchrl's `EGreedyModule` is joint: with probability eps it replaces the whole multi one-hot (all
D branches) by one uniform draw under the mask, so a branch's explored choice is always seen
beside D - 1 random others. `BranchEGreedyModule` draws a coin per branch instead: with
probability eps that branch alone is re-drawn uniformly among its allowed entries, and the others
keep their greedy choice. It has the interface callers use of `EGreedyModule` (an `eps` buffer
set with `eps.fill_`, `step(frames)` annealing, `eps_init` / `eps_end` / `annealing_num_steps`,
exploring only under `ExplorationType.RANDOM` or none).

The draw is an inverse CDF per branch: r ~ U{0 .. k_d - 1}, k_d the branch's allowed count, picks
the allowed entry whose running count within the branch is r + 1. Exactly one entry per branch,
always an allowed one; a branch with nothing allowed counts as fully allowed (`actions.allowed`).
"""

from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import MultiOneHot
from torchrl.envs.utils import ExplorationType, exploration_type


class BranchEGreedyModule(TensorDictModuleBase):
    """Epsilon-greedy per branch over a multi one-hot action under a mask.

    Args:
        spec: the action's `MultiOneHot` spec (its `nvec` gives the branches).
        eps_init: initial exploration rate of every branch.
        eps_end: the rate `step` anneals to.
        annealing_num_steps: frames over which `step` goes from eps_init to eps_end.
        action_key: the greedy multi one-hot to perturb (rewritten in place).
        action_mask_key: the mask to draw under (None: every entry allowed).
        device: where the eps buffers live (the module follows `.to()` like any nn.Module).
    """

    def __init__(
        self,
        spec: MultiOneHot,
        eps_init: float = 1.0,
        eps_end: float = 0.1,
        annealing_num_steps: int = 1000,
        *,
        action_key: NestedKey = "action",
        action_mask_key: NestedKey | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        if eps_end > eps_init:
            raise ValueError(f"eps should decrease over time or stay constant: eps_init {eps_init} < eps_end {eps_end}")
        if annealing_num_steps < 1:
            raise ValueError(f"annealing_num_steps must be >= 1, got {annealing_num_steps}")
        self.action_key, self.action_mask_key = action_key, action_mask_key
        self.in_keys = [action_key] + ([action_mask_key] if action_mask_key is not None else [])
        self.out_keys = [action_key]
        super().__init__()
        self.spec = spec
        self.nvec = [int(n) for n in spec.nvec]
        self.annealing_num_steps = int(annealing_num_steps)
        self.register_buffer("eps_init", torch.as_tensor(eps_init, dtype=torch.float32, device=device))
        self.register_buffer("eps_end", torch.as_tensor(eps_end, dtype=torch.float32, device=device))
        self.register_buffer("eps", torch.as_tensor(eps_init, dtype=torch.float32, device=device))
        # entry -> its branch, and each branch's first entry (the running count restarts there)
        self.register_buffer(
            "_branch_of",
            torch.repeat_interleave(torch.arange(len(self.nvec)), torch.tensor(self.nvec)),
            persistent=False,
        )
        self.register_buffer("_sizes", torch.tensor(self.nvec), persistent=False)
        self.register_buffer(
            "_starts", torch.tensor([sum(self.nvec[:d]) for d in range(len(self.nvec))]), persistent=False
        )

    def step(self, frames: int = 1) -> None:
        """Anneal eps linearly by `frames` frames towards eps_end (as `EGreedyModule.step`)."""
        drop = frames * (self.eps_init - self.eps_end) / self.annealing_num_steps
        self.eps.copy_(torch.maximum(self.eps_end, self.eps - drop))

    def draw(self, mask: torch.Tensor) -> torch.Tensor:
        """A uniform choice per branch among the allowed entries of `mask` [..., N]: long multi one-hot."""
        mask = mask.to(torch.bool)
        branch_of, starts, sizes = (b.to(mask.device) for b in (self._branch_of, self._starts, self._sizes))
        count = torch.zeros((*mask.shape[:-1], len(self.nvec)), dtype=torch.long, device=mask.device)
        count.index_add_(-1, branch_of, mask.to(torch.long))
        mask = mask | (count == 0)[..., branch_of]  # a branch with nothing allowed is fully allowed
        count = torch.where(count == 0, sizes, count)
        pick = (torch.rand(count.shape, device=mask.device) * count).long().clamp_(max=count - 1)  # 0 .. k_d - 1
        running = mask.to(torch.long).cumsum(-1)
        before = torch.where(starts > 0, running[..., (starts - 1).clamp(min=0)], torch.zeros_like(count))
        within = running - before[..., branch_of]  # allowed entries up to here, counted within the branch
        return (mask & (within == (pick + 1)[..., branch_of])).to(torch.long)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Re-draw each branch of the action with probability eps (under RANDOM or no exploration type)."""
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return tensordict
        action = tensordict.get(self.action_key)
        if action.shape[-1] != len(self._branch_of):
            raise ValueError(f"action has {action.shape[-1]} entries, the branches {self.nvec} need {sum(self.nvec)}")
        mask = (
            tensordict.get(self.action_mask_key)
            if self.action_mask_key is not None
            else torch.ones_like(action, dtype=torch.bool)
        )
        branch_of = self._branch_of.to(action.device)
        redraw = torch.rand((*action.shape[:-1], len(self.nvec)), device=action.device) < self.eps.to(action.device)
        drawn = self.draw(mask.to(action.device)).to(action.dtype)
        tensordict.set(self.action_key, torch.where(redraw[..., branch_of], drawn, action))
        return tensordict


__all__ = ["BranchEGreedyModule"]
