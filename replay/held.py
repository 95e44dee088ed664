"""Which batches of each actor the replay holds: merged ranges of their `seq`s.

An actor numbers its batches seq0, seq0 + 1, ... from its start time in microseconds, so one
incarnation's batches form one range and a restarted actor starts a new, higher one. Ranges, not
a high-water mark: after a replay restart an actor re-sends what was not acknowledged while new
batches may already be arriving, so holes get filled out of order. A batch whose seq lies in a
range is a duplicate; acknowledgements carry the last few ranges, and an actor forgets every
batch they cover.
"""

from __future__ import annotations

import bisect

MAX_RANGES = 64
"""Ranges kept per actor; beyond it the two oldest are merged (only a forged stream of scattered
seqs gets here; the cost is that a seq between them would count as held)."""


class HeldSeqs:
    """Per actor id, sorted disjoint inclusive ranges [lo, hi] of the seqs held."""

    def __init__(self) -> None:
        self.ranges: dict[str, list[list[int]]] = {}

    def __contains__(self, key: tuple[str, int]) -> bool:
        actor, seq = key
        rs = self.ranges.get(actor, [])
        i = bisect.bisect_right(rs, [seq, float("inf")]) - 1
        return i >= 0 and rs[i][0] <= seq <= rs[i][1]

    def add(self, actor: str, seq: int) -> bool:
        """Record `seq` of `actor`; False when it was held already (a duplicate)."""
        if (actor, seq) in self:
            return False
        rs = self.ranges.setdefault(actor, [])
        i = bisect.bisect_right(rs, [seq, float("inf")])  # rs[i - 1] starts at or before seq
        left = i > 0 and rs[i - 1][1] == seq - 1
        right = i < len(rs) and rs[i][0] == seq + 1
        if left and right:
            rs[i - 1][1] = rs[i][1]
            del rs[i]
        elif left:
            rs[i - 1][1] = seq
        elif right:
            rs[i][0] = seq
        else:
            rs.insert(i, [seq, seq])
            if len(rs) > MAX_RANGES:
                rs[0:2] = [[rs[0][0], rs[1][1]]]
        return True

    def last(self, n: int = 8) -> dict[str, list[list[int]]]:
        """The last `n` ranges of every actor (what an acknowledgement carries), copied."""
        return {actor: [list(r) for r in rs[-n:]] for actor, rs in self.ranges.items()}

    def state(self) -> dict[str, list[list[int]]]:
        return {actor: [list(r) for r in rs] for actor, rs in self.ranges.items()}

    def load(self, state: dict[str, list[list[int]]]) -> None:
        """Restore `state()`; entries that are not [lo, hi] pairs of ints are skipped."""
        self.ranges = {}
        for actor, rs in state.items():
            good = sorted([int(lo), int(hi)] for lo, hi in rs if int(lo) <= int(hi))
            self.ranges[str(actor)] = good


__all__ = ["HeldSeqs", "MAX_RANGES"]
