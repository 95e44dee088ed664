"""torchrl's private buffer state, as `replay.torchrl_state` reads and writes it, still behaves as
the replay relies on: a torchrl upgrade that changes it fails here, by name."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictPrioritizedReplayBuffer

from risnoma.replay.torchrl_state import priority_eps, set_tree_values, set_writer_cursor, tree_values, writer_cursor

ALPHA = 0.6


def _buffer(capacity: int = 8) -> TensorDictPrioritizedReplayBuffer:
    rb = TensorDictPrioritizedReplayBuffer(
        alpha=ALPHA, beta=0.4, storage=LazyTensorStorage(capacity), priority_key="priority"
    )
    rb.set_rng(torch.Generator().manual_seed(0))
    return rb


def _td(n: int, start: int = 0) -> TensorDict:
    return TensorDict(
        {
            "x": torch.arange(start, start + n, dtype=torch.float32),
            "priority": torch.arange(1, n + 1, dtype=torch.float32),
        },
        [n],
    )


def test_tree_values_are_the_priorities_raised_to_alpha() -> None:
    rb = _buffer()
    rb.extend(_td(4))
    eps = priority_eps(rb)
    assert 0 <= eps < 1e-3
    expected = (torch.arange(1, 5, dtype=torch.float64) + eps) ** ALPHA
    assert torch.allclose(tree_values(rb, torch.arange(4)).double(), expected, rtol=1e-5)


def test_written_tree_values_drive_sampling_and_weights() -> None:
    rb = _buffer()
    rb.extend(_td(4))
    set_tree_values(rb, torch.arange(4), torch.tensor([1e-6, 1e-6, 1e-6, 1.0]))
    assert torch.allclose(tree_values(rb, torch.arange(4)), torch.tensor([1e-6, 1e-6, 1e-6, 1.0]))
    sample = rb.sample(64)
    assert (sample["index"] == 3).float().mean() > 0.95  # slot 3 holds nearly all the mass
    # the max priority was refreshed from the tree: a new item gets the max, not a stale one
    rb.extend(TensorDict({"x": torch.ones(1)}, [1]))
    assert torch.allclose(tree_values(rb, torch.tensor([4])), torch.tensor([1.0]), rtol=1e-4)


def test_the_writer_cursor_sets_the_next_slot() -> None:
    rb = _buffer(capacity=4)
    rb.extend(_td(4))
    assert writer_cursor(rb) == 0  # full and wrapped
    set_writer_cursor(rb, 2)
    slots = rb.extend(_td(1, start=100))
    assert int(slots.reshape(-1)[0]) == 2 and writer_cursor(rb) == 3
    assert float(rb.storage[2]["x"]) == 100.0
