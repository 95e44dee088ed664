"""`risnoma replay`: the prioritized replay role.

Receives `TransitionBatch`es from every actor, validates each one (a bad message is counted per
source key and logged at a limited rate, never fatal), stores them with the actors' initial
priorities, pushes `SampleBatch`es to each learner as far as its `Demand` credits (additive: each
Demand grants that many more batches) and the rate limiter allow, and applies `PriorityUpdate`s.

Zenoh callbacks only hand the received bytes to one queue; a single loop thread does all the work,
so the receive path is never blocked (inserts are never refused: see `replay.limiter`).

At least once (with a checkpoint_dir): every accepted batch, priority update and served sample
is appended to `replay.log.DurableLog` and fsynced every ~100 ms before the replay acknowledges,
per actor, the highest batch seq it holds (`Ack` on `replay/acks`); actors keep what is not
acknowledged and re-send it when a (restarted) replay's liveliness token appears. A batch whose
(actor, seq) the replay already holds is dropped as a duplicate (counted). A restart loads the
last checkpoint, then replays the log since it: buffer, priorities, the limiter's counters and the
duplicate filter come back as they were at the last fsync.
"""

from __future__ import annotations

import logging
import queue
import struct
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import zenoh

from risnoma.bus.net.keys import Keys
from risnoma.bus.net.session import open_session_or_log
from risnoma.bus.role.core import Every, Inbox, Rejects, Role
from risnoma.bus.role.options import RoleOptions, parse_role_args, room_table
from risnoma.bus.role.process import STOP_DEADLINE_S, setup_process
from risnoma.bus.wire.codec import BusDecodeError, decode, encode
from risnoma.bus.wire.envelope import batch_identity
from risnoma.bus.wire.messages import Ack, Demand, PriorityUpdate, RunDims, TransitionBatch
from risnoma.replay.buffer import CheckpointError, PrioritizedReplay, find_checkpoint
from risnoma.replay.config import ReplayConfig
from risnoma.replay.held import HeldSeqs
from risnoma.replay.limiter import RateLimiter
from risnoma.replay.log import DurableLog

log = logging.getLogger("risnoma.replay")

_DRAIN = 256  # messages handled per pass before serving learners again
_BATCHES_PER_PASS = 16  # sample batches sent per pass before reading the inbox again
_LOG_EVERY_S = 10.0
_ACK_SOON_S = 0.05  # an actor's token appearing is acknowledged within this (a flood of tokens: 20 acks/s at most)
_ACK_ACTORS_SEEN_S = 600.0  # acknowledgements name the actors heard from in the last ten minutes only
_MAX_ACTORS = 4096  # actor ids acknowledged at most (what an Ack may carry)
_CHECKPOINT_RETRY_S = 60.0  # after a failed checkpoint, the log's size does not force another for this long
_SEQ_SKEW_US = 300_000_000  # actors number batches from their start time in us: a seq this far ahead of now is forged
# Log records: a kind byte, then the message's bytes as they arrived (T, P), a sample's size (S),
# the actor id of a duplicate dropped (D: so the count survives a crash too), or a jump of the item
# keys after a restart (K), so that replaying the log gives every transition the key it had.
_TRANSITIONS, _PRIORITIES, _SAMPLED, _DUPLICATE, _KEYS = b"T", b"P", b"S", b"D", b"K"
_COUNT = struct.Struct("<q")


@dataclass
class Args(RoleOptions):
    """The prioritized replay service: validates and stores transitions, serves sample batches on demand.
    Example: risnoma replay --config deploy/local.toml --checkpoint-dir runs/myrun/replay"""

    replay: ReplayConfig = field(default_factory=ReplayConfig)


class ReplayService:
    """The replay role's state and loop (one thread; Zenoh callbacks only enqueue)."""

    def __init__(self, args: Args, session: zenoh.Session, dims: RunDims) -> None:
        self.args, self.cfg, self.session, self.dims = args, args.replay, session, dims
        self.ident = args.id
        self.keys = Keys(args.bus.run)
        self.role = Role("replay", self.ident, session, self.keys, args.status_file)
        self.buffer = PrioritizedReplay(self.cfg, dims)
        self.limiter = RateLimiter(self.cfg.min_size, self.cfg.samples_per_insert, self.cfg.error_buffer)
        self.credits: dict[str, int] = {}
        self.seq: Counter[str] = Counter()
        self.accepted_by_actor: Counter[str] = Counter()
        self.rejects = Rejects(log, loud=3, every_s=_LOG_EVERY_S)
        self.counters: Counter[str] = Counter()
        self.restored = 0
        # (kind, key, bytes) from the subscribers' callbacks, bounded by the bytes it holds
        self._inbox = Inbox(
            max_bytes=self.cfg.max_inbox_mib << 20, size=lambda item: len(item[2]) + 64, kind=lambda item: item[0]
        )
        self._batch_pubs: dict[str, zenoh.Publisher] = {}
        self._rate_mark = (time.monotonic(), 0, 0)
        self._rates = {"inserts_per_s": 0.0, "samples_per_s": 0.0}
        self._subs: list[zenoh.Subscriber] = []
        self._samples_at_start = 0
        # At least once: the log, what each actor's stream holds (highest seq), what is on disk.
        self.log: DurableLog | None = None
        if self.cfg.checkpoint_dir is not None and self.cfg.durable_log:
            self.log = DurableLog(self.cfg.checkpoint_dir.with_name(self.cfg.checkpoint_dir.name + ".log"))
        self.held = HeldSeqs()
        self.refused = HeldSeqs()  # batches of known actors received and refused (acknowledged as such)
        self.durable: dict[str, list[list[int]]] = {}
        self.duplicates: Counter[str] = Counter()
        self._replaying = False
        self._log_bytes = 0  # appended since the last checkpoint
        self._ack_pub: zenoh.Publisher | None = None
        self._actors_up: Any = None  # actors' liveliness tokens (a new one is acknowledged at once)
        self._ack_soon = False
        self._synced = time.monotonic()
        self._acked_at = 0.0
        self._acked: dict[str, list[list[int]]] = {}
        self._seen: dict[str, float] = {}  # actor id -> when a batch of it last came (monotonic)
        self._checkpoint_failed = -_CHECKPOINT_RETRY_S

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
        self.accepted_by_actor.update({str(k): int(v) for k, v in extra.get("accepted_by_actor", {}).items()})
        self.duplicates.update({str(k): int(v) for k, v in extra.get("duplicates", {}).items()})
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
        start = getattr(self, "_log_from", 0)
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

    def subscribe(self) -> None:
        """Declare the three subscribers (their callbacks only enqueue the bytes) and the watch on
        actors' tokens."""

        def handler(kind: str):
            def enqueue(sample: zenoh.Sample) -> None:
                self._inbox.offer((kind, str(sample.key_expr), sample.payload.to_bytes()))

            return enqueue

        for kind, key in (
            ("transitions", self.keys.transitions_all()),
            ("demand", self.keys.demand_all()),
            ("priorities", self.keys.priorities()),
        ):
            self._subs.append(self.role.subscriber(kind, key, handler(kind)))
        # Before the replay's own token: an actor that sees it and starts is acknowledged at once.
        self._actors_up = self.role.watch_alive("actor", zenoh.handlers.RingChannel(1))  # never blocks Zenoh

    # ---- handling ------------------------------------------------------------------
    def _reject(self, source: str, exc: Exception, control: bool) -> None:
        self.rejects("control message" if control else "message", source, exc)

    def handle(self, kind: str, source: str, data: bytes) -> None:
        """Validate and apply one received message."""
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
            elif kind == "demand":
                demand = decode(data, expected=Demand, max_bytes=self.cfg.max_message_bytes, source=source)
                self.keys.batches(demand.learner_id)  # a learner id that cannot be a key chunk is rejected here
                if demand.credits == 0:  # the learner is leaving: send it nothing more
                    self.credits.pop(demand.learner_id, None)
                else:
                    credits = self.credits.get(demand.learner_id, 0) + int(demand.credits)
                    self.credits[demand.learner_id] = min(credits, self.cfg.max_credits)
            else:
                update = decode(data, expected=PriorityUpdate, max_bytes=self.cfg.max_message_bytes, source=source)
                self._log(_PRIORITIES, data)
                self.counters["priority_updates"] += self.buffer.update(update)
                self.counters["priority_messages"] += 1
        except (BusDecodeError, ValueError) as exc:
            self._reject(source, exc, control=kind != "transitions")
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

    def sync(self, force: bool = False) -> None:
        """fsync the log when due (then what it holds is durable) and acknowledge per actor."""
        now = time.monotonic()
        if (
            self.log is not None
            and self.log.unsynced
            and (
                force
                or self.log.unsynced >= self.cfg.log_sync_every_n
                or now - self._synced >= self.cfg.log_sync_every_s
            )
        ):
            self.log.sync()
            self._synced = now
        if self.log is None or not self.log.unsynced:  # everything appended is on disk (or no log: in memory)
            recent = {a for a, t in self._seen.items() if now - t < _ACK_ACTORS_SEEN_S}
            self.durable = {a: rs for a, rs in self.held.last().items() if a in recent}
        if self._actors_up is not None and self._actors_up.try_recv() is not None:
            self._ack_soon = True  # an actor's token came (or went): one (re)starting waits for an ack
        due = now - self._acked_at >= (_ACK_SOON_S if self._ack_soon else self.cfg.ack_every_s)
        if self._ack_pub is not None and (self.durable != self._acked or due):
            self._ack_soon = False
            refused = {a: rs for a, rs in self.refused.last().items() if a in self._seen}
            self._ack_pub.put(encode(Ack(f"replay{self.ident}", dict(self.durable), refused)))
            self._acked, self._acked_at = dict(self.durable), now

    def drain(self, timeout: float) -> int:
        """Handle what is queued (waiting up to `timeout` s for the first message); returns how many."""
        handled = 0
        try:
            item = self._inbox.get(timeout=timeout) if timeout > 0 else self._inbox.get_nowait()
            while True:
                self.handle(*item)
                handled += 1
                if handled >= _DRAIN:
                    break
                item = self._inbox.get_nowait()
        except queue.Empty:
            pass
        return handled

    def serve(self) -> int:
        """Send batches to learners with credits while the limiter allows; returns how many were sent."""
        sent = 0
        n = self.cfg.batch_size
        for learner_id in list(self.credits):
            while self.credits[learner_id] > 0 and sent < _BATCHES_PER_PASS:
                if not self.limiter.can_sample(n, len(self.buffer)):
                    return sent
                batch = self.buffer.sample(n, learner_id, self.seq[learner_id])
                pub = self._batch_pubs.get(learner_id)
                if pub is None:
                    pub = self._batch_pubs[learner_id] = self.role.publisher("batches", self.keys.batches(learner_id))
                pub.put(encode(batch))
                self.seq[learner_id] += 1
                self.credits[learner_id] -= 1
                self.limiter.sampled(n)
                self._log(_SAMPLED, _COUNT.pack(n))
                self.counters["batches_sent"] += 1
                sent += 1
        return sent

    # ---- reporting -----------------------------------------------------------------
    def _update_rates(self) -> None:
        now = time.monotonic()
        t0, i0, s0 = self._rate_mark
        if now - t0 >= 0.5:
            self._rates = {
                "inserts_per_s": (self.counters["inserts"] - i0) / (now - t0),
                "samples_per_s": (self.limiter.samples - s0) / (now - t0),
            }
            self._rate_mark = (now, self.counters["inserts"], self.limiter.samples)

    def snapshot(self) -> dict[str, Any]:
        """The flat counters (metrics and status share them)."""
        self._update_rates()
        c = self.counters
        return {
            "size": len(self.buffer),
            "stored": len(self.buffer),
            "capacity": self.cfg.capacity,
            "inserts": c["inserts"],
            "messages": c["messages"],
            **self._rates,
            "samples": self.limiter.samples - self._samples_at_start,
            "batches_sent": c["batches_sent"],
            "rejected": self.rejects.by_what["message"],
            "rejected_control": self.rejects.by_what["control message"],
            "ratio": self.limiter.ratio,
            "ratio_ok": self.limiter.ratio_ok,
            "limiter_inserts": self.limiter.inserts,
            "limiter_samples": self.limiter.samples,
            "priority_updates": c["priority_updates"],
            "priority_ignored": self.buffer.ignored_indices,
            "priority_stale": self.buffer.stale_updates,
            "credits": sum(self.credits.values()),
            "backlog": len(self._inbox),
            "inbox_bytes": self._inbox.bytes,
            "inbox_dropped": sum(self._inbox.dropped.values()),
            "beta": self.buffer.beta,
            "restored": self.restored,
            "checkpoints": c["checkpoints"],
            "duplicates": sum(self.duplicates.values()),
            "log_replayed": c["log_replayed"],
            "log_bad": c["log_bad"],
            "log_torn": self.log.torn if self.log is not None else 0,
            "log_bytes": self._log_bytes,
            "disk_error": self.log.error if self.log is not None else None,
            "disk_failures": self.log.failures if self.log is not None else 0,
            "log_held": self.log.held if self.log is not None else 0,
            "log_skipped": c["log_skipped"],
        }

    def status(self) -> dict[str, Any]:
        """Counters for the status file: the snapshot plus per-actor and per-source tables."""
        return {
            **self.snapshot(),
            "accepted_by_actor": dict(self.accepted_by_actor),
            "inbox_dropped_by_kind": dict(self._inbox.dropped),
            "duplicates_by_actor": dict(self.duplicates),
            "acked_by_actor": dict(self.durable),
            "rejected_by_source": dict(self.rejects.by_source),
            "credits_by_learner": dict(self.credits),
        }

    def metrics(self) -> dict[str, Any]:
        """Flat metrics: the snapshot plus `accepted.<actor_id>`."""
        return {**self.snapshot(), **{f"accepted.{a}": n for a, n in self.accepted_by_actor.items()}}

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

    # ---- loop ----------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        """Ingest, serve and report until `stop`; then drain, checkpoint and write the final status."""
        role = self.role
        self._samples_at_start = self.limiter.samples
        status, metrics = Every(role.status.min_interval_s), Every(self.cfg.metrics_every_s)
        checkpoint = Every(self.cfg.checkpoint_every_s)
        self._ack_pub = role.publisher("acks", self.keys.acks())
        while not stop.is_set():
            self.drain(timeout=0.02)
            self.sync()
            self.serve()
            if status.due():
                role.write_status(self.status())
            if metrics.due():
                role.publish_metrics(self.metrics())
            if checkpoint.due() or (
                self._log_bytes > self.cfg.max_log_mib << 20
                and time.monotonic() - self._checkpoint_failed > _CHECKPOINT_RETRY_S
            ):
                self.checkpoint()
                checkpoint.last = time.monotonic()
        # What has arrived is applied and checkpointed before anything of Zenoh is torn down, so a
        # slow teardown (or the stop deadline firing) cannot cost stored transitions.
        while self.drain(timeout=0):
            pass
        self.checkpoint()

        # Nothing new arrives once the subscribers are undeclared; what comes meanwhile is applied
        # too. They are undeclared from another thread while this one drains: a callback waiting
        # for room in a full inbox must not hold the undeclare up.
        def _undeclare_all() -> None:
            for sub in self._subs:
                role.undeclare(sub)

        undeclaring = threading.Thread(target=_undeclare_all, daemon=True)
        undeclaring.start()
        late = 0
        while undeclaring.is_alive() or len(self._inbox):
            late += self.drain(timeout=0.02)
        if late:
            self.checkpoint()
        self.sync(force=True)  # the last word: everything held is acknowledged
        if self.log is not None:
            self.log.close()
        final = self.status()
        role.write_status(final, final=True)
        role.publish_metrics(self.metrics())
        log.info(
            "stopped: %d stored, %d inserted from %d actor(s), %d rejected, %d batches sent, ratio %.2f",
            final["stored"],
            final["inserts"],
            len(self.accepted_by_actor),
            final["rejected"],
            final["batches_sent"],
            final["ratio"],
        )


def run_dims(args: Args) -> RunDims:
    """The run's dimensions, from the system config's `[room]` table (its schema, `RoomConfig`,
    is all of the simulator this imports)."""
    from risnoma.policy.room_config import RoomConfig

    room = RoomConfig.from_dict(room_table(args.config))
    return RunDims(room.obs_dim, room.nvec)


def main(argv: list[str]) -> int:
    """`risnoma replay [--config F] [--connect E] [--run R] [--capacity N] ...`; returns the exit status."""
    args = parse_role_args(Args, argv, prog="risnoma replay", section="replay")  # bad values: exit 2
    stop = setup_process("replay", args.id, args.threads, stop_deadline_s=STOP_DEADLINE_S["replay"])
    try:
        dims = run_dims(args)
    except ValueError as exc:
        log.error("bad [room] configuration: %s", exc)
        return 2
    session = open_session_or_log(args.bus, log, "replay")
    if session is None:
        return 1
    with session:
        service = ReplayService(args, session, dims)
        with service.role:  # leaving: token, then the batch publishers
            service.restore()
            service.replay_log()
            service.subscribe()
            service.role.alive()  # after subscribing: "ready"
            log.info(
                "replay up: capacity %d, min size %d, %g samples per insert, batch %d, run %s",
                args.replay.capacity,
                args.replay.min_size,
                args.replay.samples_per_insert,
                args.replay.batch_size,
                args.bus.run,
            )
            service.run(stop)
    return 0
