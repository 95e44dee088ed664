"""A rate limiter in the manner of Reverb's `MinSize` + `SampleToInsertRatio`, on the sample side only.

Sampling is allowed when the buffer holds at least `min_size` transitions and, after the sample,
`samples <= samples_per_insert * inserts + error_buffer` (counted in transitions).

Unlike Reverb, inserts are never blocked. The replay's Zenoh receive path also carries the
learners' demand and priorities, so holding back a transitions message would stall those too,
and it would leave actors hanging in a blocking `put` at shutdown. When learners are slower than
`samples_per_insert` asks for, the ratio simply falls below its target; `ratio_ok` in the metrics
says whether it is inside [spi - error_buffer / inserts, spi + error_buffer / inserts].
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class RateLimiter:
    """Counts inserted and sampled transitions and decides whether a sample may be taken.

    Attributes:
        min_size: no sampling below this buffer size (Reverb MinSize).
        samples_per_insert: target sampled transitions per inserted transition.
        error_buffer: how far (in sampled transitions) sampling may run ahead of the target.
        inserts: transitions inserted so far.
        samples: transitions sampled so far.
    """

    min_size: int
    samples_per_insert: float
    error_buffer: float
    inserts: int = 0
    samples: int = 0

    def insert(self, n: int) -> None:
        """Record `n` inserted transitions (never refused: see the module docstring)."""
        self.inserts += int(n)

    def can_sample(self, n: int, size: int) -> bool:
        """Whether `n` transitions may be sampled from a buffer of `size` now."""
        if size < max(self.min_size, 1):
            return False
        return self.samples + n <= self.samples_per_insert * self.inserts + self.error_buffer

    def sampled(self, n: int) -> None:
        """Record `n` sampled transitions."""
        self.samples += int(n)

    @property
    def ratio(self) -> float:
        """Sampled per inserted transition so far (0 before any insert)."""
        return self.samples / self.inserts if self.inserts else 0.0

    @property
    def ratio_ok(self) -> bool:
        """Whether the ratio is within samples_per_insert +- error_buffer / inserts."""
        if self.inserts == 0:
            return self.samples == 0
        slack = self.error_buffer / self.inserts
        return self.samples_per_insert - slack <= self.ratio <= self.samples_per_insert + slack

    def state(self) -> dict[str, int]:
        """The counters, for a checkpoint."""
        return {"inserts": self.inserts, "samples": self.samples}

    def load_state(self, state: dict[str, int]) -> None:
        """Restore the counters of :meth:`state`."""
        self.inserts, self.samples = int(state["inserts"]), int(state["samples"])
