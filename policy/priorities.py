"""What an actor computes from its own copy of the network besides the action: its Ape-X
exploration rate and each transition's initial priority (Horgan et al. 2018)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

MIN_PRIORITY = 1e-6


def apex_epsilon(base: float, index: int, max_actors: int, alpha: float = 7.0) -> float:
    """Ape-X per-actor exploration rate over a planned maximum of M actors:
    eps_i = eps ** (1 + alpha * min(i, M - 1) / (M - 1)); eps for M = 1.

    Horgan et al. 2018, section 4.1 (alpha = 7, eps = 0.4) spread the schedule over the N actors
    of a run; spreading it over M >= N instead makes an actor's rate depend on its own id only, so
    an actor that joins a running system changes no other actor's (ids from M on take the smallest).
    """
    if not 0.0 <= base <= 1.0:
        raise ValueError(f"epsilon must lie in [0, 1], got {base}")
    if max_actors < 1 or index < 0:
        raise ValueError(f"need max_actors >= 1 and index >= 0, got max_actors={max_actors}, index={index}")
    if max_actors == 1:
        return float(base)
    return float(base ** (1.0 + alpha * min(index, max_actors - 1) / (max_actors - 1)))


def _branch_max(values: Tensor, nvec: Sequence[int]) -> Tensor:
    """Sum over branches of each branch's maximum: the joint max of a branch-additive Q. [B]"""
    return torch.stack([part.max(-1).values for part in values.split(list(nvec), -1)], -1).sum(-1)


def initial_priorities(
    action_value: Tensor,
    action: Tensor,
    reward: Tensor,
    terminated: Tensor,
    next_values: Tensor,
    nvec: Sequence[int],
    gamma: float | Tensor,
) -> Tensor:
    """Ape-X initial priorities |r + gamma (1 - terminated) max_a' Q(s', a') - Q(s, a)|, >= 1e-6.

    Args:
        action_value: [B, sum(nvec)] masked per-branch values at s (the policy's "action_value").
        action: [B, sum(nvec)] multi one-hot of the action taken (never a masked entry).
        reward: [B] or [B, 1].
        terminated: [B] or [B, 1] bool: no bootstrap from a true terminal state.
        next_values: [B, sum(nvec)] masked per-branch values at s' (masked entries very negative).
        nvec: branch sizes.
        gamma: discount: a float, or [B] (gamma ** k for n-step transitions).

    Returns:
        [B] float32 priorities. Joint Q(s, a) is the sum of the chosen per-branch values, and
        max_a' Q(s', a') the sum of the per-branch masked maxima (design.md: Q is branch-additive).
    """
    chosen = (action_value * action.to(action_value.dtype)).sum(-1)
    bootstrap = _branch_max(next_values, nvec)
    not_term = 1.0 - terminated.reshape(-1).to(chosen.dtype)
    target = reward.reshape(-1).to(chosen.dtype) + gamma * not_term * bootstrap
    return (target - chosen).abs().clamp_min(MIN_PRIORITY).to(torch.float32)


__all__ = ["MIN_PRIORITY", "apex_epsilon", "initial_priorities"]
