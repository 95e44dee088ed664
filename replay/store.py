"""The replay's store, without the bus: the prioritized buffer, the rate limiter's counters,
what each actor's stream holds, the write-ahead log and the checkpoint (`replay.service` serves it).

At least once (with a checkpoint_dir): every accepted batch, priority update and served sample
is appended to `replay.log.DurableLog` (fsynced by the service every ~100 ms before it acknowledges,
per actor, the highest batch seq it holds). A batch whose (actor, seq) the store already holds is
dropped as a duplicate (counted). A restart loads the last checkpoint, then replays the log since
it: buffer, priorities, the limiter's counters and the duplicate filter come back as they were at
the last fsync.
"""

from __future__ import annotations

import logging
import struct
import time
from collections import Counter

from risnoma.bus.role.core import Rejects
from risnoma.bus.wire.codec import BusDecodeError, decode
from risnoma.bus.wire.envelope import batch_identity
from risnoma.bus.wire.messages import PriorityUpdate, RunDims, TransitionBatch
from risnoma.replay.buffer import CheckpointError, PrioritizedReplay, find_checkpoint
from risnoma.replay.config import ReplayConfig
from risnoma.replay.held import HeldSeqs
from risnoma.replay.limiter import RateLimiter
from risnoma.replay.log import DurableLog

log = logging.getLogger("risnoma.replay")

_LOG_EVERY_S = 10.0
_MAX_ACTORS = 4096  # actor ids acknowledged at most (what an Ack may carry)
_CHECKPOINT_RETRY_S = 60.0  # after a failed checkpoint, the log's size does not force another for this long
_SEQ_SKEW_US = 300_000_000  # actors number batches from their start time in us: a seq this far ahead of now is forged
# Log records: a kind byte, then the message's bytes as they arrived (T, P), a sample's size (S),
# the actor id of a duplicate dropped (D: so the count survives a crash too), or a jump of the item
# keys after a restart (K), so that replaying the log gives every transition the key it had.
_TRANSITIONS, _PRIORITIES, _SAMPLED, _DUPLICATE, _KEYS = b"T", b"P", b"S", b"D", b"K"
_COUNT = struct.Struct("<q")


class ReplayStore:
    """What the replay holds and how it comes back after a crash (see the module docstring)."""

    def __init__(self, cfg: ReplayConfig, dims: RunDims) -> None:
        self.cfg, self.dims = cfg, dims
        self.buffer = PrioritizedReplay(cfg, dims)
        self.limiter = RateLimiter(cfg.min_size, cfg.samples_per_insert, cfg.error_buffer)
        self.accepted_by_actor: Counter[str] = Counter()
        self.rejects = Rejects(log, loud=3, every_s=_LOG_EVERY_S)
        self.counters: Counter[str] = Counter()
        self.restored = 0
        # At least once: the log, what each actor's stream holds (highest seq), what is on disk.
        self.log: DurableLog | None = None
        if cfg.checkpoint_dir is not None and cfg.durable_log:
            self.log = DurableLog(cfg.checkpoint_dir.with_name(cfg.checkpoint_dir.name + ".log"))
        self.held = HeldSeqs()
        self.refused = HeldSeqs()  # batches of known actors received and refused (acknowledged as such)
        self.durable: dict[str, list[list[int]]] = {}
        self.duplicates: Counter[str] = Counter()
        self._replaying = False
        self._log_bytes = 0  # appended since the last checkpoint
        self._log_from = 0  # the log segment the restored checkpoint was taken before
        self._seen: dict[str, float] = {}  # actor id -> when a batch of it last came (monotonic)
        self._checkpoint_failed = -_CHECKPOINT_RETRY_S

    def checkpoint_due(self) -> bool:
        """The log since the last checkpoint outgrew `max_log_mib` (and no checkpoint failed lately)."""
        return (
            self._log_bytes > self.cfg.max_log_mib << 20
            and time.monotonic() - self._checkpoint_failed > _CHECKPOINT_RETRY_S
        )

    def sampled(self, n: int) -> None:
        """A sample batch of `n` transitions went out: the limiter counts it, the log holds it."""
        self.limiter.sampled(n)
        self._log(_SAMPLED, _COUNT.pack(n))

    # ---- start ---------------------------------------------------------------------
    def restore(self) -> None:
        """Load the checkpoint in checkpoint_dir, if there is one (a bad one is logged and skipped)."""
        if self.cfg.checkpoint_dir is None:
            return
        found = find_checkpoint(self.cfg.checkpoint_dir)
        if found is None:
            log.info("no checkpoint in %s: starting empty", self.cfg.checkpoint_dir)
            return
        try:
            state = self.buffer.load(found)
        except CheckpointError as exc:
            log.error("not restoring: %s; starting empty", exc)
            return
        extra = state.get("extra", {})
        limiter = extra.get("limiter")
        if limiter:
            self.limiter.load_state(limiter)
        self.held.load(extra.get("held", {}))
        accepted = {str(k): int(v) for k, v in extra.get("accepted_by_actor", {}).items()}
        self.accepted_by_actor.update(accepted)
        self.duplicates.update({str(k): int(v) for k, v in extra.get("duplicates", {}).items()})
        # what the checkpoint holds was inserted before: counted, as the log's records replayed are
        self.counters["inserts"] += sum(accepted.values())
        self.restored = len(self.buffer)
        log.info(
            "restored %d transitions from %s (limiter: %d inserted, %d sampled; %d batches sampled)",
            self.restored,
            found,
            self.limiter.inserts,
            self.limiter.samples,
            self.buffer.sampled_batches,
        )
        self._log_from = int(extra.get("log_from", 0))

    def replay_log(self) -> int:
        """Apply the log written since the last checkpoint (after `restore`); returns the records."""
        if self.log is None:
            return 0
        start = self._log_from
        n, self._replaying = 0, True
        try:
            for record in self.log.read(start):
                kind, body = record[:1], record[1:]
                try:
                    if kind == _TRANSITIONS:
                        self.handle("transitions", "log", body)
                    elif kind == _PRIORITIES:
                        self.handle("priorities", "log", body)
                    elif kind == _SAMPLED:
                        self.limiter.sampled(_COUNT.unpack(body)[0])
                        self.buffer.sampled_batches += 1
                    elif kind == _DUPLICATE:
                        self.duplicates[body.decode()] += 1
                    elif kind == _KEYS:
                        self.buffer.inserted += _COUNT.unpack(body)[0]
                    else:
                        raise ValueError(f"unknown record kind {kind!r}")
                except Exception as exc:  # noqa: BLE001  (one bad record must not stop every restart)
                    self.counters["log_bad"] += 1
                    log.error("log record %d from segment %d on skipped: %s", n, start, exc)
                n += 1
        finally:
            self._replaying = False
        # Item keys handed out before the crash for records that never reached the disk must not
        # name new transitions: a learner's in-flight priority update for them is then stale.
        if self.restored or n:
            self.buffer.inserted += self.cfg.capacity
            self._log(_KEYS, _COUNT.pack(self.cfg.capacity))
        self.durable = self.held.last()
        self.counters["log_replayed"] = n
        if n:
            log.info(
                "replayed %d log records from segment %d on: %d transitions stored, streams of %d actor(s)",
                n,
                start,
                len(self.buffer),
                len(self.held.ranges),
            )
        return n

    # ---- handling ------------------------------------------------------------------
    def handle(self, kind: str, source: str, data: bytes) -> None:
        """Validate and apply one received message: a transition batch (`kind` "transitions") or a
        priority update ("priorities"); `source` is the key it came on ("log": replayed)."""
        try:
            if kind == "transitions":
                msg = decode(
                    data, expected=TransitionBatch, dims=self.dims, max_bytes=self.cfg.max_message_bytes, source=source
                )
                if source != "log" and source.rsplit("/", 1)[-1] != msg.actor_id:
                    raise ValueError(f"a batch of actor {msg.actor_id!r} on another actor's key")
                if source != "log" and msg.seq > time.time() * 1e6 + _SEQ_SKEW_US:
                    raise ValueError(
                        f"batch seq {msg.seq} lies in the future (actors number batches from "
                        "their start time in microseconds)"
                    )
                if msg.actor_id in self._seen or len(self._seen) < _MAX_ACTORS:
                    self._seen[msg.actor_id] = time.monotonic()
                if (msg.actor_id, msg.seq) in self.held:  # a re-sent batch this replay holds
                    self.duplicates[msg.actor_id] += 1
                    self.counters["duplicates"] += 1
                    self._log(_DUPLICATE, msg.actor_id.encode())
                    return
                self._log(_TRANSITIONS, data)
                self.held.add(msg.actor_id, msg.seq)
                n = self.buffer.add(msg)
                self.limiter.insert(n)
                self.accepted_by_actor[msg.actor_id] += n
                self.counters["inserts"] += n
                self.counters["messages"] += 1
            elif kind == "priorities":
                update = decode(data, expected=PriorityUpdate, max_bytes=self.cfg.max_message_bytes, source=source)
                self._log(_PRIORITIES, data)
                self.counters["priority_updates"] += self.buffer.update(update)
                self.counters["priority_messages"] += 1
            else:
                raise ValueError(f"no such message kind {kind!r}")
        except (BusDecodeError, ValueError) as exc:
            self.rejects("message" if kind == "transitions" else "control message", source, exc)
            if kind == "transitions" and source != "log":  # say so to its sender, who would keep it otherwise
                ident = batch_identity(data)
                if (
                    ident is not None
                    and source.rsplit("/", 1)[-1] == ident[0]
                    and (ident[0] in self._seen or len(self._seen) < _MAX_ACTORS)
                ):
                    self.refused.add(*ident)
                    self._seen[ident[0]] = time.monotonic()

    def _log(self, kind: bytes, data: bytes) -> None:
        if self.log is not None and not self._replaying:
            if self.log.error is not None and kind in (_PRIORITIES, _SAMPLED):
                # The disk is full: priorities and sample counts are not held for it (a restart
                # would come back with the older ones); transitions are, until it writes again.
                self.counters["log_skipped"] += 1
                return
            self.log.append(kind + data)
            self._log_bytes += len(data) + 9

    def checkpoint(self) -> None:
        """Write the checkpoint (a failure is logged, not fatal)."""
        if self.cfg.checkpoint_dir is None:
            return
        if self.log is not None and self.log.error is not None:
            log.warning("not checkpointing: the log cannot write (%s)", self.log.error)
            self._checkpoint_failed = time.monotonic()
            return
        started = time.monotonic()
        log_from = self.log.roll() if self.log is not None else 0  # what comes next goes past the checkpoint
        extra = {
            "limiter": self.limiter.state(),
            "held": self.held.state(),
            "accepted_by_actor": dict(self.accepted_by_actor),
            "duplicates": dict(self.duplicates),
            "log_from": log_from,
        }
        try:
            self.buffer.save(self.cfg.checkpoint_dir, extra=extra)
        except OSError as exc:
            log.error("checkpoint to %s failed: %s", self.cfg.checkpoint_dir, exc)
            self._checkpoint_failed = time.monotonic()
            return
        if self.log is not None:
            self.log.drop_before(log_from)
            self._log_bytes = 0
        self.counters["checkpoints"] += 1
        log.info(
            "checkpointed %d transitions to %s (%.2f s)",
            len(self.buffer),
            self.cfg.checkpoint_dir,
            time.monotonic() - started,
        )


__all__ = ["ReplayStore"]
