"""`risnoma learner`: the distributed learner role.

It trains the same `Learner` as the single-process trainer, on `SampleBatch`es that the replay
service pushes as the learner's `Demand` credits allow, keeping `inflight` batches on the way so
that it never waits on the network. After every update it returns the new priorities; every
`weights_every` updates it publishes versioned `Weights` (and answers a `get` on the weights key
for late joiners); it checkpoints, and now and then evaluates the greedy policy on fixed
endpoint sets and publishes the result.
"""

from __future__ import annotations

import json
import logging
import queue
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import tyro
import zenoh
from tensordict import TensorDictBase

from risnoma.bus.net.keys import Keys
from risnoma.bus.net.session import open_session_or_log
from risnoma.bus.role.core import Every, Inbox, Rejects, Role
from risnoma.bus.role.files import free_bytes
from risnoma.bus.role.options import RoleOptions, parse_role_args, room_table
from risnoma.bus.role.process import STOP_DEADLINE_S, setup_process
from risnoma.bus.wire.codec import BusDecodeError, decode, encode
from risnoma.bus.wire.messages import Demand, Endpoints, PriorityUpdate, RunDims, SampleBatch, Weights
from risnoma.learner.checkpoint import find_checkpoint, load_checkpoint, save_checkpoint, write_snapshot
from risnoma.learner.loss import Learner
from risnoma.learner.metrics import close_loggers, tensorboard_logger
from risnoma.policy.config import LearnerConfig
from risnoma.policy.device import resolve_device

if TYPE_CHECKING:
    from torchrl.record.loggers import Logger

log = logging.getLogger("risnoma.learner.service")
_REASK_S = 10.0  # no sample batch for this long: ask the replay again (lost credits)
_MAX_BATCH_INBOX_BYTES = 256 << 20


@dataclass
class LearnerServiceConfig:
    """How the learner role runs (the network and loss settings are `[learner]`)."""

    inflight: int = 4
    """Sample batches requested ahead (credits), so updates never wait on the network."""
    weights_every: int = 25
    """Publish weights every this many updates."""
    updates: int = 0
    """Stop after this many updates (0: until stopped)."""
    eval_every_s: float = 60.0
    """Greedy evaluation on fixed endpoint sets this often (0: only at the end)."""
    eval_episodes: int = 4
    """Endpoint sets of each evaluation."""
    eval_seed: int = 1234
    """Seed of the evaluation endpoint sets (the same sets every time)."""
    checkpoint_every_s: float = 30.0
    """Checkpoint this often (and at the end); a restarted learner resumes from the latest."""
    snapshot_every_s: float = 0.0
    """Write the online and target networks to <out>/snapshots/ this often (0: never), for bench/time_to_target.py."""
    out: Path | None = None
    """Run folder: checkpoint/, eval.json and the final trajectory figure go here."""
    resume: Annotated[Path | None, tyro.conf.arg(help_behavior_hint="(default: <out>/checkpoint when it exists)")] = (
        None
    )
    """Resume from this checkpoint folder (a learner restarted after a crash goes on from its own)."""
    metrics_every_s: float = 1.0
    """Publish metrics this often."""
    seed: int = 0
    """Seeds the network's initial weights."""
    device: str = "auto"
    """Where the networks and the update run: auto (CUDA when present), cpu, cuda or cuda:N; on
    CUDA each sample batch lands in pinned memory and moves without blocking."""


@dataclass
class Args(RoleOptions):
    """The distributed learner: trains on replay batches, publishes priorities and weights.
    Example: risnoma learner --config deploy/local.toml --out runs/myrun"""

    learner: LearnerConfig = field(default_factory=LearnerConfig)
    learner_service: LearnerServiceConfig = field(default_factory=LearnerServiceConfig)


def to_loss_batch(msg: SampleBatch) -> TensorDictBase:
    """A SampleBatch as the TensorDict `Learner.update` takes: its transitions as they travelled
    (the keys `DQNLoss` reads, `bus.wire.transition`) and the importance weights."""
    batch = msg.batch.data
    batch.set("priority_weight", msg.priority_weight)
    return batch


class _Evaluator:
    """Greedy rollouts of the current network on the same endpoint sets every time: `episodes`
    uniform sets until the predictor's candidates arrive, then those (all of them, from then on:
    `source` says which an evaluation used)."""

    def __init__(self, room, episodes: int, seed: int) -> None:
        from risnoma.actors.room import RoomEnv

        self.room = room
        self.env = RoomEnv(room, batch_size=[episodes], seed=seed)
        self.sets = self.env.draw_endpoint_sets(episodes)
        self.seed = seed
        self.source = "uniform"

    def use_candidates(self, sets: Sequence[Sequence[Sequence[float]]]) -> None:
        """Evaluate on the predictor's candidate sets from now on (checked against the room)."""
        import numpy as np

        from risnoma.actors.room import RoomEnv

        array = np.asarray(sets, dtype=np.float64)
        env = RoomEnv(self.room, batch_size=[len(array)], seed=self.seed)
        env.assign_endpoints(array)  # a ValueError names a set that breaks the room's rules
        self.env, self.sets, self.source = env, array, "predictor"

    def run(self, learner: Learner):
        from risnoma.learner.evaluate import evaluate_policy, summarise

        reports = evaluate_policy(self.room, "learned", self.sets, learner, seed=self.seed, env=self.env)
        return reports, summarise(reports)["mean"]


def _curves(out: Path | None) -> list[Logger]:
    """torchrl's loggers for the learner's curves by update: CSV always (<out>/learner/scalars/<name>.csv,
    "step,value"), TensorBoard as well when it is installed (<out>/tensorboard/learner/); none without --out."""
    if not out:
        return []
    from torchrl.record.loggers import CSVLogger

    loggers = [CSVLogger("learner", log_dir=str(out))]
    board = tensorboard_logger("learner", Path(out) / "tensorboard")
    return loggers if board is None else [*loggers, board]


class LearnerRole:
    """State and loop of one learner process."""

    def __init__(self, args: Args, session: zenoh.Session) -> None:
        from risnoma.policy.room_config import RoomConfig

        self.args, self.cfg = args, args.learner_service
        self.session = session
        self.ident = args.id
        self.room = RoomConfig.from_dict(room_table(args.config))
        self.nvec = tuple(self.room.nvec)
        self.dims = RunDims(self.room.obs_dim, self.nvec)
        resume = self.cfg.resume
        if resume is None and self.cfg.out:  # a restarted learner goes on where it stopped
            resume = find_checkpoint(Path(self.cfg.out) / "checkpoint")
        self.version = 0
        self.device = resolve_device(self.cfg.device)
        if resume:
            self.learner, state = load_checkpoint(resume, args.learner, device=self.device)
            # Versions keep growing across restarts: actors ignore weights older than theirs.
            self.version = int(state.get("counters", {}).get("weights_version", 0))
            log.info("resumed from %s at %d updates, weights version %d", resume, self.learner.updates, self.version)
        else:
            self.learner = Learner(
                args.learner,
                self.room.obs_dim,
                self.nvec,
                seed=self.cfg.seed,
                device=self.device,
                cells=self.room.cells,
            )
        log.info("learner on %s", self.device)
        self.keys = Keys(args.bus.run)
        self.rejects = Rejects(log)
        self.counters: dict[str, Any] = {  # counts, and the latest evaluation's results (None before one)
            "updates": self.learner.updates,
            "batches_received": 0,
            "reasked": 0,
            "weights_version": self.version,
            "loss": 0.0,
            "updates_per_s": 0.0,
            "eval_sum_rate": None,
            "eval_arrived": None,
            "evaluations": 0,
            "demo_sampled": 0,  # demonstrations among the transitions trained on
            "checkpoint_failures": 0,
            "checkpoint_error": None,
        }
        self.role = role = Role("learner", self.ident, session, self.keys, args.status_file)
        self._latest_weights: bytes = b""
        # Batches come against credits (a few in flight), so a legitimate replay never fills this;
        # what does not fit is dropped and counted, never waited for (a blocked receive path would
        # stall the router towards this process): a flood on this key cannot hold the learner up.
        self._batch_inbox = Inbox(max_bytes=_MAX_BATCH_INBOX_BYTES, size=lambda item: len(item[1]) + 64)
        self._batches = role.subscriber(
            "batches",
            self.keys.batches(self.ident),
            lambda s: self._batch_inbox.offer((str(s.key_expr), s.payload.to_bytes())),
        )
        self._demand = role.publisher("demand", self.keys.demand(self.ident))
        self._priorities = role.publisher("priorities", self.keys.priorities())
        self._weights = role.publisher("weights", self.keys.weights())
        self._queries: queue.Queue = queue.Queue()
        role.queryable("weights", self.keys.weights(), self._queries.put)
        # A replay that (re)starts has no credits of ours: ask again when its token appears.
        self._replay_up = role.watch_alive("replay", zenoh.handlers.RingChannel(16))  # a flood drops, never blocks
        self._endpoints = role.subscriber("endpoints", self.keys.endpoints(), zenoh.handlers.RingChannel(1))
        self._recent: deque[tuple[float, int]] = deque(maxlen=64)
        self.evaluator = _Evaluator(self.room, self.cfg.eval_episodes, self.cfg.eval_seed)
        self.curves = _curves(self.cfg.out)

    # ---- publishing ---------------------------------------------------------------------
    def publish_weights(self) -> None:
        self.version += 1
        state = {k: v.detach().cpu().contiguous() for k, v in self.learner.net.state_dict().items()}
        self._latest_weights = encode(Weights(self.version, state, self.ident))
        self._weights.put(self._latest_weights)
        self.counters["weights_version"] = self.version

    def _answer_queries(self) -> None:
        while True:
            try:
                query = self._queries.get_nowait()
            except queue.Empty:
                return
            with query:
                if query.payload is not None and len(query.payload.to_bytes()):
                    query.reply_err("the weights key takes no request payload")
                elif self._latest_weights:
                    query.reply(self.keys.weights(), self._latest_weights)
                else:
                    query.reply_err("no weights published yet")

    def ask(self, credits: int) -> None:
        self._demand.put(encode(Demand(self.ident, credits)))

    # ---- the loop -----------------------------------------------------------------------
    def train_on(self, raw: tuple[str, bytes]) -> None:
        key, data = raw
        try:
            msg = decode(data, expected=SampleBatch, dims=self.dims, source=key)
        except BusDecodeError as exc:
            self.rejects("sample batch", key, exc)
            return
        self.counters["batches_received"] += 1
        batch = to_loss_batch(msg)
        if self.device.type == "cuda":
            batch = batch.pin_memory()  # so that its copy to the GPU does not block this thread
        out = self.learner.update(batch)
        priority = batch["priority"].detach().float().clamp_min(1e-6)
        self._priorities.put(encode(PriorityUpdate(msg.index, priority, self.ident)))
        self.counters["updates"] = self.learner.updates
        self.counters["loss"] = out["loss"]
        for extra in ("margin_loss", "reward_loss"):  # with demo_weight, allocation_reward
            if extra in out:
                self.counters[extra] = out[extra]
        self.counters["demo_sampled"] += int(batch["demo"].sum())
        self._recent.append((time.monotonic(), self.learner.updates))
        if self.learner.updates % self.cfg.weights_every == 0:
            self.publish_weights()

    def _take_endpoints(self, payload: bytes, source: str) -> None:
        if self.evaluator.source == "predictor":
            return  # the same sets every time: the first candidates stay
        try:
            msg = decode(payload, expected=Endpoints, source=source)
            self.evaluator.use_candidates(msg.sets)
        except (BusDecodeError, ValueError) as exc:
            self.rejects("endpoints", source, exc)
            return
        log.info("evaluating on the predictor's %d candidate sets from now on", len(msg.sets))

    def _poll_endpoints(self) -> None:
        sample = self._endpoints.try_recv()
        if sample is not None:
            self._take_endpoints(sample.payload.to_bytes(), str(sample.key_expr))

    def evaluate(self, final: bool = False) -> None:
        self._poll_endpoints()
        started = time.monotonic()
        reports, mean = self.evaluator.run(self.learner)
        self.counters["eval_sum_rate"] = mean["sum_rate"]
        self.counters["eval_arrived"] = mean["arrived"]
        self.counters["evaluations"] += 1
        self._log_curves("eval_sum_rate", "eval_arrived")
        log.info(
            "evaluation at %d updates: sum-rate %.2f, arrived %.0f%% (%.1f s)",
            self.learner.updates,
            mean["sum_rate"],
            100 * mean["arrived"],
            time.monotonic() - started,
        )
        if self.cfg.out:
            out = Path(self.cfg.out)
            out.mkdir(parents=True, exist_ok=True)
            doc = {
                "updates": self.learner.updates,
                "weights_version": self.version,
                "time": time.time(),
                "endpoints_source": self.evaluator.source,
                "mean": mean,
                "endpoints": self.evaluator.sets.tolist(),
                "episodes": [r.summary() for r in reports],
            }
            (out / "eval.json").write_text(json.dumps(doc, indent=2))  # the latest
            with open(out / "eval.jsonl", "a") as history:  # every evaluation, one line each
                history.write(
                    json.dumps({k: doc[k] for k in ("updates", "weights_version", "time", "endpoints_source", "mean")})
                    + "\n"
                )
            if final:
                from risnoma.learner.plots import trajectory_figure

                trajectory_figure(
                    self.room,
                    reports[0],
                    out / "trajectory.png",
                    title=f"learned policy after {self.learner.updates} updates",
                )

    def checkpoint(self) -> None:
        """Write the checkpoint; a failed write (a full disk) is said once and counted, the previous
        checkpoint stays whole, and training goes on."""
        if not self.cfg.out:
            return
        path = Path(self.cfg.out) / "checkpoint"
        try:
            save_checkpoint(
                path,
                self.learner,
                counters={"updates": self.learner.updates, "weights_version": self.version},
                room=self.room,
            )
        except OSError as exc:
            if not self.counters["checkpoint_failures"]:
                log.error(
                    "checkpoint to %s failed: %s (%s bytes free); the previous one stays, training goes on",
                    path,
                    exc.strerror or exc,
                    free_bytes(path.parent),
                )
            self.counters["checkpoint_failures"] += 1
            self.counters["checkpoint_error"] = f"{path}: {exc.strerror or exc}"
            return
        self.counters["checkpoint_error"] = None

    def report(self) -> dict[str, Any]:
        """The counters as status files and metrics carry them (rejections counted by `Rejects`)."""
        return {
            **self.counters,
            "batches_rejected": self.rejects.by_what["sample batch"],
            "batches_dropped": sum(self._batch_inbox.dropped.values()),
            "endpoints_rejected": self.rejects.by_what["endpoints"],
        }

    def _log_curves(self, *names: str) -> None:
        for logger in self.curves:
            for name in names:
                value = self.counters.get(name)
                if isinstance(value, (int, float)):
                    logger.log_scalar(name, float(value), step=self.learner.updates)

    def _rates(self) -> None:
        if len(self._recent) >= 2:
            (t0, u0), (t1, u1) = self._recent[0], self._recent[-1]
            self.counters["updates_per_s"] = (u1 - u0) / max(t1 - t0, 1e-9)

    def run(self, stop) -> int:
        self.publish_weights()  # version 1: actors start acting with the initial network
        self.role.fetch("endpoints", self.keys.endpoints(), 1.0, self._take_endpoints)  # a predictor already up
        self.ask(self.cfg.inflight)
        metrics, evaluation = Every(self.cfg.metrics_every_s), Every(self.cfg.eval_every_s)
        checkpoint = Every(self.cfg.checkpoint_every_s)
        snapshot = Every(self.cfg.snapshot_every_s or 3600.0)
        # Credits can be lost (a replay whose inbox was full drops what comes): with no batch for a
        # while, ask again (credits add up at the replay, capped there; a few too many cost nothing).
        reask, last_batch = Every(_REASK_S), time.monotonic()
        while not stop.is_set():
            self._answer_queries()
            while (token := self._replay_up.try_recv()) is not None:
                if token.kind == zenoh.SampleKind.PUT:
                    log.info("replay %s is up: asking for %d batches", token.key_expr, self.cfg.inflight)
                    self.ask(self.cfg.inflight)
            try:
                raw = self._batch_inbox.get_nowait()
            except queue.Empty:
                raw = None
            if raw is None:
                time.sleep(0.002)
                if time.monotonic() - last_batch > _REASK_S and reask.due():
                    self.ask(self.cfg.inflight)
                    self.counters["reasked"] += 1
            else:
                last_batch = time.monotonic()
                self.train_on(raw)
                self.ask(1)  # one credit back for the batch just consumed
            if metrics.due():
                self._rates()
                self.role.publish_metrics(self.report())
                self.role.write_status(self.report())
                self._log_curves("loss", "updates_per_s", "weights_version")
            if evaluation.due():
                self.evaluate()
                evaluation.last = time.monotonic()  # the next one a full interval after this one ended
            if checkpoint.due():
                self.checkpoint()
            if self.cfg.snapshot_every_s > 0 and self.cfg.out and snapshot.due():
                write_snapshot(self.cfg.out, self.learner, {"time": time.time(), "weights_version": self.version})
            if self.cfg.updates and self.learner.updates >= self.cfg.updates:
                log.info("reached %d updates", self.learner.updates)
                break
        self._finish()
        return 0

    def _finish(self) -> None:
        self.ask(0)  # withdraw the credits left: the replay sends nothing more to a learner that leaves
        self.publish_weights()
        self.evaluate(final=True)
        self.checkpoint()
        self._rates()
        self.role.publish_metrics(self.report())
        self.role.write_status(self.report(), final=True)
        close_loggers(self.curves)
        time.sleep(0.3)  # let the last puts leave before the session closes


def main(argv: list[str]) -> int:
    """`risnoma learner [--config FILE] [--connect ...] [--updates U] [--out DIR] ...`."""
    args = parse_role_args(Args, argv, "risnoma learner", section=("learner", "learner_service"))
    stop = setup_process("learner", args.id, args.threads, stop_deadline_s=STOP_DEADLINE_S["learner"])
    try:
        resolve_device(args.learner_service.device)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    session = open_session_or_log(args.bus, log, "learner")
    if session is None:
        return 1
    with session:
        learner = LearnerRole(args, session)
        with learner.role:  # leaving: token, then queryable, publishers and subscribers
            learner.role.alive()  # ready: weights can be fetched
            return learner.run(stop)
