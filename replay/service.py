"""`risnoma replay`: the prioritized replay role.

Receives `TransitionBatch`es from every actor, validates each one (a bad message is counted per
source key and logged at a limited rate, never fatal), stores them with the actors' initial
priorities, pushes `SampleBatch`es to each learner as far as its `Demand` credits (additive: each
Demand grants that many more batches) and the rate limiter allow, and applies `PriorityUpdate`s.

Zenoh callbacks only hand the received bytes to one queue; a single loop thread does all the work,
so the receive path is never blocked (inserts are never refused: see `replay.limiter`).

At least once (with a checkpoint_dir): what the store (`replay.store`) appends to its write-ahead
log is fsynced every ~100 ms, then the replay acknowledges, per actor, the highest batch seq it
holds (`Ack` on `replay/acks`); actors keep what is not acknowledged and re-send it when a
(restarted) replay's liveliness token appears. A restart loads the last checkpoint and replays
the log since it before it subscribes (`ReplayStore.restore`, `replay_log`).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import zenoh

from risnoma.bus.net.keys import Keys
from risnoma.bus.net.session import open_session_or_log
from risnoma.bus.role.core import Every, Inbox, Role
from risnoma.bus.role.options import RoleOptions, parse_role_args, room_table
from risnoma.bus.role.process import STOP_DEADLINE_S, setup_process
from risnoma.bus.wire.codec import BusDecodeError, decode, encode
from risnoma.bus.wire.messages import Ack, Demand, RunDims
from risnoma.replay.config import ReplayConfig
from risnoma.replay.store import ReplayStore

log = logging.getLogger("risnoma.replay")

_DRAIN = 256  # messages handled per pass before serving learners again
_BATCHES_PER_PASS = 16  # sample batches sent per pass before reading the inbox again
_ACK_SOON_S = 0.05  # an actor's token appearing is acknowledged within this (a flood of tokens: 20 acks/s at most)
_ACK_ACTORS_SEEN_S = 600.0  # acknowledgements name the actors heard from in the last ten minutes only


@dataclass
class Args(RoleOptions):
    """The prioritized replay service: validates and stores transitions, serves sample batches on demand.
    Example: risnoma replay --config deploy/local.toml --checkpoint-dir runs/myrun/replay"""

    replay: ReplayConfig = field(default_factory=ReplayConfig)


class ReplayService(ReplayStore):
    """The replay role: its store on the bus, and the loop (one thread; Zenoh callbacks only enqueue)."""

    def __init__(self, args: Args, session: zenoh.Session, dims: RunDims) -> None:
        super().__init__(args.replay, dims)
        self.args, self.session = args, session
        self.ident = args.id
        self.keys = Keys(args.bus.run)
        self.role = Role("replay", self.ident, session, self.keys, args.status_file)
        self.credits: dict[str, int] = {}
        self.seq: Counter[str] = Counter()
        # (kind, key, bytes) from the subscribers' callbacks, bounded by the bytes it holds
        self._inbox = Inbox(
            max_bytes=self.cfg.max_inbox_mib << 20, size=lambda item: len(item[2]) + 64, kind=lambda item: item[0]
        )
        self._batch_pubs: dict[str, zenoh.Publisher] = {}
        self._rate_mark = (time.monotonic(), 0, 0)
        self._rates = {"inserts_per_s": 0.0, "samples_per_s": 0.0}
        self._subs: list[zenoh.Subscriber] = []
        self._samples_at_start = 0
        self._ack_pub: zenoh.Publisher | None = None
        self._actors_up: Any = None  # actors' liveliness tokens (a new one is acknowledged at once)
        self._ack_soon = False
        self._synced = time.monotonic()
        self._acked_at = float("-inf")  # the first is due at once (0.0 is not long ago on a machine up < ack_every_s)
        self._acked: dict[str, list[list[int]]] = {}

    # ---- start ---------------------------------------------------------------------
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
    def handle(self, kind: str, source: str, data: bytes) -> None:
        """Validate and apply one received message (a learner's demand here, the rest in the store)."""
        if kind != "demand":
            return super().handle(kind, source, data)
        try:
            demand = decode(data, expected=Demand, max_bytes=self.cfg.max_message_bytes, source=source)
            self.keys.batches(demand.learner_id)  # a learner id that cannot be a key chunk is rejected here
        except (BusDecodeError, ValueError) as exc:
            self.rejects("control message", source, exc)
            return
        if demand.credits == 0:  # the learner is leaving: send it nothing more
            self.credits.pop(demand.learner_id, None)
        else:
            credits = self.credits.get(demand.learner_id, 0) + int(demand.credits)
            self.credits[demand.learner_id] = min(credits, self.cfg.max_credits)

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
                self.sampled(n)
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
            if checkpoint.due() or self.checkpoint_due():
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
