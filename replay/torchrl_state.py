"""The few private parts of torchrl's prioritized buffer the replay needs, in one place.

torchrl 0.14 has no public way to read a slot's sampling priority, to write the sum/min trees
back exactly (a checkpoint restored without re-deriving priorities), or to set the round-robin
writer's cursor (the FIFO overwrite order of a full buffer after a restore); its own `dumps` /
`loads` do all three but write the whole capacity and a pickle. So these functions touch
`PrioritizedSampler._sum_tree`, `._min_tree`, `._eps`, `._recompute_max_priority_from_tree` and
`RoundRobinWriter._cursor`, and nothing else in the project does.
`tests/test_replay_torchrl_state.py` checks each against torchrl's observable behaviour, so an
upgrade that changes them fails there, loudly, and not in a checkpoint.
"""

from __future__ import annotations

import torch
from torchrl.data import TensorDictPrioritizedReplayBuffer


def tree_values(rb: TensorDictPrioritizedReplayBuffer, index: torch.Tensor) -> torch.Tensor:
    """The sum tree's values (p + eps) ** alpha at storage slots `index`."""
    return torch.as_tensor(rb.sampler._sum_tree[index])


def set_tree_values(rb: TensorDictPrioritizedReplayBuffer, index: torch.Tensor, values: torch.Tensor) -> None:
    """Write (p + eps) ** alpha at slots `index` into both trees and refresh the max priority."""
    rb.sampler._sum_tree[index] = values
    rb.sampler._min_tree[index] = values
    rb.sampler._recompute_max_priority_from_tree()


def priority_eps(rb: TensorDictPrioritizedReplayBuffer) -> float:
    """The eps torchrl adds to every priority before raising it to alpha."""
    return float(rb.sampler._eps)


def writer_cursor(rb: TensorDictPrioritizedReplayBuffer) -> int:
    """The slot the writer fills next."""
    return int(rb._writer._cursor)


def set_writer_cursor(rb: TensorDictPrioritizedReplayBuffer, cursor: int) -> None:
    """Make the writer fill slot `cursor` next."""
    rb._writer._cursor = int(cursor)


__all__ = ["tree_values", "set_tree_values", "priority_eps", "writer_cursor", "set_writer_cursor"]
