"""The actor's bookkeeping, kept free of Zenoh so it can be tested alone: batching of transitions
and episode statistics (the Ape-X epsilon and the initial priorities are the policy's:
`policy.priorities`).
"""

from __future__ import annotations

from collections import deque

import torch
from tensordict import TensorDictBase
from torch import Tensor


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
            ready.append(whole[start : start + self.size].contiguous())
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
        self._sum += sum_rate.reshape(-1).to("cpu", torch.float64)
        finished = done.reshape(-1).to("cpu", torch.bool)
        n = int(finished.sum())
        if n:
            self.recent.extend(self._sum[finished].tolist())
            self._sum[finished] = 0.0
            self.episodes += n
        return n

    def recent_mean(self) -> float:
        """Mean trajectory sum-rate of the recent window (nan before the first episode ends)."""
        return sum(self.recent) / len(self.recent) if self.recent else float("nan")


class Outbox:
    """The batches an actor has published that the replay has not acknowledged yet, in order:
    (seq, transitions, encoded bytes), each with when it was last sent. Bounded: when `full`, the
    actor waits (backpressure)."""

    def __init__(self, max_batches: int) -> None:
        if max_batches < 1:
            raise ValueError(f"outbox size must be >= 1, got {max_batches}")
        self.max_batches = max_batches
        self._items: deque[tuple[int, int, bytes]] = deque()
        self._sent_at: dict[int, float] = {}
        self.highest_acked = -1

    def __len__(self) -> int:
        return len(self._items)

    @property
    def full(self) -> bool:
        return len(self._items) >= self.max_batches

    def add(self, seq: int, transitions: int, payload: bytes, now: float = 0.0) -> None:
        self._items.append((seq, transitions, payload))
        self._sent_at[seq] = now

    def stale(self, now: float, older_than_s: float) -> list[tuple[int, int, bytes]]:
        """The batches last sent more than `older_than_s` ago (lost on the way: the replay acks
        within a fraction of a second), marked as sent `now`: the caller sends them again."""
        out = [item for item in self._items if now - self._sent_at[item[0]] > older_than_s]
        for item in out:
            self._sent_at[item[0]] = now
        return out

    def ack(self, ranges: list[list[int]]) -> tuple[int, int]:
        """Forget every batch whose seq lies in one of `ranges` ([lo, hi], inclusive); returns
        (batches, transitions) forgotten."""
        keep: deque[tuple[int, int, bytes]] = deque()
        batches = transitions = 0
        self.highest_acked = max([self.highest_acked, *(hi for _, hi in ranges)])
        for item in self._items:
            if any(lo <= item[0] <= hi for lo, hi in ranges):
                batches += 1
                transitions += item[1]
                self._sent_at.pop(item[0], None)
            else:
                keep.append(item)
        self._items = keep
        return batches, transitions

    def pending(self) -> list[tuple[int, int, bytes]]:
        """What is not acknowledged, oldest first (to re-send)."""
        return list(self._items)
