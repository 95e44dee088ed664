"""Settings of the replay role (`[replay]` table of the system config, or `risnoma replay` flags)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro


@dataclass
class ReplayConfig:
    """The prioritized replay's settings: the replay service's, and the single-process trainer's buffer."""

    capacity: int = 100_000
    """Transitions kept; the oldest are overwritten first (FIFO) once full."""
    alpha: float = 0.6
    """Priority exponent: sampling probability is proportional to priority**alpha (PER eq. (1))."""
    beta_start: float = 0.4
    """Importance-sampling exponent at the first sampled batch."""
    beta_end: float = 1.0
    """Importance-sampling exponent after beta_samples batches (annealed linearly)."""
    beta_samples: int = 20_000
    """Sampled batches over which beta anneals linearly from beta_start to beta_end."""
    batch_size: int = 128
    """Transitions per SampleBatch sent to a learner."""
    min_size: int = 1000
    """Rate limiter (Reverb MinSize): no sampling until the buffer holds this many transitions."""
    samples_per_insert: float = 8.0
    """Rate limiter (Reverb SampleToInsertRatio): target sampled transitions per inserted one."""
    error_buffer: float = 10_000.0
    """Rate limiter: how many sampled transitions the ratio may run ahead of samples_per_insert * inserts."""
    max_credits: int = 1024
    """Credits kept per learner at most (a restarted learner re-asking cannot pile up unbounded debt)."""
    ack_every_s: float = 1.0
    """Acknowledgements are repeated this often even when nothing changed (late joiners); an actor's
    liveliness token appearing is acknowledged at once (it waits for an ack before it numbers a batch)."""
    checkpoint_dir: Annotated[Path | None, tyro.conf.arg(help_behavior_hint="(default: none, no checkpoints)")] = None
    """Where the buffer is checkpointed (and restored from at start)."""
    checkpoint_every_s: float = 180.0
    """Seconds between checkpoints (one is also written at shutdown)."""
    max_message_bytes: int = 16 << 20
    """Incoming messages larger than this are rejected before parsing."""
    durable_log: bool = True
    """With a checkpoint_dir: write every accepted transition batch, priority update and sample to
    a log beside it (<checkpoint_dir>.log/) and fsync it before acknowledging (at-least-once: a
    restarted replay loses nothing it acknowledged; actors re-send the rest)."""
    log_sync_every_s: float = 0.1
    """fsync the log (then acknowledge) at least this often while records wait."""
    log_sync_every_n: int = 32
    """...or once this many records wait."""
    max_log_mib: int = 1024
    """Checkpoint early once the log since the last checkpoint holds this many MiB (bounds the disk)."""
    max_inbox_mib: int = 128
    """Messages received but not yet handled, at most this many MiB: beyond it what arrives is
    dropped and counted (`inbox_dropped`), so a flood cannot grow the replay's memory without bound
    (actors re-send unacknowledged batches; the learner asks again for batches it waits for)."""
    metrics_every_s: float = 1.0
    """Seconds between metrics messages."""
    seed: Annotated[int | None, tyro.conf.arg(help_behavior_hint="(default: none, nondeterministic)")] = None
    """Seed of the sampler's random generator."""

    def beta_at(self, progress: float) -> float:
        """The importance-sampling exponent at `progress` in [0, 1] of its schedule: linear from
        beta_start to beta_end (the replay's progress is sampled batches / beta_samples, the
        single-process trainer's frames / planned frames)."""
        frac = min(1.0, max(0.0, float(progress)))
        return self.beta_start + (self.beta_end - self.beta_start) * frac

    def __post_init__(self) -> None:
        if self.capacity <= 0 or self.batch_size <= 0:
            raise ValueError(f"capacity ({self.capacity}) and batch_size ({self.batch_size}) must be > 0")
        if not 0.0 <= self.alpha or not 0.0 <= self.beta_start <= 1.0 or not 0.0 <= self.beta_end <= 1.0:
            raise ValueError(
                f"need alpha >= 0 and betas in [0, 1] (alpha={self.alpha}, "
                f"beta_start={self.beta_start}, beta_end={self.beta_end})"
            )
        if self.samples_per_insert <= 0 or self.error_buffer < 0 or self.min_size < 0:
            raise ValueError("samples_per_insert must be > 0, error_buffer and min_size >= 0")
        if not self.ack_every_s > 0:
            raise ValueError(f"ack_every_s must be > 0, got {self.ack_every_s}")
        if self.checkpoint_dir is not None:
            self.checkpoint_dir = Path(self.checkpoint_dir)
