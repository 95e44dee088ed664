"""The actor's arithmetic, kept free of Zenoh so it can be tested alone: the Ape-X epsilon schedule,
initial priorities from the actor's own network, batching of transitions, episode statistics.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torch import Tensor


MIN_PRIORITY = 1e-6


def apex_epsilon(base: float, index: int, n_actors: int, alpha: float = 7.0) -> float:
    """Ape-X per-actor exploration rate: eps_i = eps ** (1 + alpha * i / (n - 1)); eps for n = 1.

    Horgan et al. 2018, section 4.1 (alpha = 7, eps = 0.4).
    """
    if not 0.0 <= base <= 1.0:
        raise ValueError(f"epsilon must lie in [0, 1], got {base}")
    if n_actors < 1 or index < 0:
        raise ValueError(f"need n_actors >= 1 and index >= 0, got n_actors={n_actors}, index={index}")
    if n_actors == 1:
        return float(base)
    return float(base ** (1.0 + alpha * index / (n_actors - 1)))


def _branch_max(values: Tensor, nvec: Sequence[int]) -> Tensor:
    """Sum over branches of each branch's maximum: the joint max of a branch-additive Q. [B]"""
    return torch.stack([part.max(-1).values for part in values.split(list(nvec), -1)], -1).sum(-1)


def initial_priorities(action_value: Tensor, action: Tensor, reward: Tensor, terminated: Tensor,
                       next_values: Tensor, nvec: Sequence[int], gamma: float) -> Tensor:
    """Ape-X initial priorities |r + gamma (1 - terminated) max_a' Q(s', a') - Q(s, a)|, >= 1e-6.

    Args:
        action_value: [B, sum(nvec)] masked per-branch values at s (the policy's "action_value").
        action: [B, sum(nvec)] multi one-hot of the action taken (never a masked entry).
        reward: [B] or [B, 1].
        terminated: [B] or [B, 1] bool: no bootstrap from a true terminal state.
        next_values: [B, sum(nvec)] masked per-branch values at s' (masked entries very negative).
        nvec: branch sizes.
        gamma: discount.

    Returns:
        [B] float32 priorities. Joint Q(s, a) is the sum of the chosen per-branch values, and
        max_a' Q(s', a') the sum of the per-branch masked maxima (design.md: Q is branch-additive).
    """
    chosen = (action_value * action.to(action_value.dtype)).sum(-1)
    bootstrap = _branch_max(next_values, nvec)
    not_term = 1.0 - terminated.reshape(-1).to(chosen.dtype)
    target = reward.reshape(-1).to(chosen.dtype) + gamma * not_term * bootstrap
    return (target - chosen).abs().clamp_min(MIN_PRIORITY).to(torch.float32)


class TransitionAccumulator:
    """Collects per-step transitions of B rooms (TensorDicts [B] with a transition's keys) and
    cuts them into batches of exactly `size`."""

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"batch size must be >= 1, got {size}")
        self.size = size
        self._parts: list[TensorDictBase] = []
        self.pending = 0

    def add(self, step: TensorDictBase) -> None:
        """Append one step's transitions (a TensorDict [B])."""
        if step.batch_dims != 1:
            raise ValueError(f"add() takes a TensorDict [B], got batch size {list(step.batch_size)}")
        self._parts.append(step)
        self.pending += int(step.batch_size[0])

    def pop_ready(self) -> list[TensorDictBase]:
        """Every full batch available now (TensorDicts of `size` rows); the rest stays."""
        ready: list[TensorDictBase] = []
        if self.pending < self.size:
            return ready
        whole = torch.cat(self._parts) if len(self._parts) > 1 else self._parts[0]
        start = 0
        while self.pending - start >= self.size:
            ready.append(whole[start:start + self.size].contiguous())
            start += self.size
        self._parts = [whole[start:].clone()] if start < self.pending else []
        self.pending -= start
        return ready


class EpisodeStats:
    """Per-room trajectory sum-rate (sum of each step's sum-rate) and the mean of the last episodes."""

    def __init__(self, n_rooms: int, window: int = 20) -> None:
        self._sum = torch.zeros(n_rooms, dtype=torch.float64)
        self.recent: deque[float] = deque(maxlen=window)
        self.episodes = 0

    def update(self, sum_rate: Tensor, done: Tensor) -> int:
        """Fold in one step ([B] or [B, 1] each); returns how many episodes ended."""
        self._sum += sum_rate.reshape(-1).to(torch.float64)
        finished = done.reshape(-1).to(torch.bool)
        n = int(finished.sum())
        if n:
            self.recent.extend(self._sum[finished].tolist())
            self._sum[finished] = 0.0
            self.episodes += n
        return n

    def recent_mean(self) -> float:
        """Mean trajectory sum-rate of the recent window (nan before the first episode ends)."""
        return sum(self.recent) / len(self.recent) if self.recent else float("nan")
