"""The prioritized replay buffer of the single-process trainer (torchrl's, unchanged) and the
importance-sampling exponent schedule shared with the replay service.

Priorities are |TD error| (the learner writes them under "priority"); the buffer raises them to
`alpha` and returns normalised importance weights (p_i / p_min)^-beta under "priority_weight",
the key `DQNLoss` reads.
"""
from __future__ import annotations

import torch
from torchrl.data import LazyTensorStorage, TensorDictPrioritizedReplayBuffer

from learner.config import LearnerConfig

PRIORITY_KEY = "priority"


def make_replay_buffer(cfg: LearnerConfig, seed: int | None = None) -> TensorDictPrioritizedReplayBuffer:
    """A `TensorDictPrioritizedReplayBuffer` over a `LazyTensorStorage` of `cfg.buffer_size`."""
    buffer = TensorDictPrioritizedReplayBuffer(
        alpha=cfg.alpha,
        beta=cfg.beta_start,
        storage=LazyTensorStorage(cfg.buffer_size),
        batch_size=cfg.batch_size,
        priority_key=PRIORITY_KEY,
    )
    if seed is not None:
        generator = torch.Generator()
        generator.manual_seed(seed)
        buffer.set_rng(generator)
    return buffer


def beta_at(update: int, total_updates: int, start: float = 0.4, end: float = 1.0) -> float:
    """Importance-sampling exponent annealed linearly from `start` to `end` over `total_updates`."""
    if total_updates <= 0:
        return end
    frac = min(1.0, max(0.0, update / total_updates))
    return start + (end - start) * frac


def set_beta(buffer: TensorDictPrioritizedReplayBuffer, beta: float) -> None:
    """Set the buffer sampler's importance-sampling exponent."""
    buffer.sampler.beta = float(beta)
