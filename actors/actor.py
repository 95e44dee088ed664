"""The actor role (`risnoma actor`): steps a batch of rooms with its own copy of the Q-network and
publishes transitions with Ape-X initial priorities.

One process, one loop:
- weights: fetched with a `get` on the weights key at start (the learner answers it), then
  followed through a subscription with a one-slot ring (latest wins), polled every
  `sync_every_steps` steps. A message that fails validation or does not fit the network is counted
  (`weights_rejected`) and logged; the actor keeps acting with the weights it had.
- endpoints: the predictor's candidate sets (a `get` at start, then a subscription) go to
  `RoomEnv.set_endpoints`; until some arrive, rooms draw endpoints uniformly (logged once).
- acting: epsilon-greedy over the masked branches with the Ape-X per-actor epsilon, joint
  (torchrl `EGreedyModule`: the whole action) or per branch (`explore = "branch"`); each
  transition's initial priority is |TD error| under the acting network.
- demonstrations (`demo_envs` > 0): that many more rooms, stepped each step by the rate-aware
  planner (quick phase search); their transitions carry `demo` = True and the acting network's
  priorities, and go into the same batches.
- output: `TransitionBatch`es of exactly `batch` transitions on `transitions/<id>`; every
  transition carries the weights version that chose it (-1 = random initial weights). Metrics go
  to `metrics/actor/<id>`, counters to the status file after every publish.
- n-step returns (`[learner] n_steps` = n > 1, `policy.nstep`): a step leaves n steps later, as
  the transition of its return over the next n steps (fewer at an episode's end).
- stop (SIGINT/SIGTERM or `max_steps`): an unfinished batch and the steps still in the n-step
  windows are dropped (never counted as sent, counted in `dropped_transitions`),
  final metrics and status are written, everything is undeclared, and the session lingers briefly
  so queued messages leave before it closes.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Annotated

import torch
import tyro
import zenoh
from tensordict import TensorDictBase

from risnoma.actors.actor_core import EpisodeStats, Outbox
from risnoma.actors.config import ActorConfig
from risnoma.actors.room import RoomEnv
from risnoma.actors.room.demos import DemoRooms
from risnoma.actors.transitions import Transitions
from risnoma.bus.net.claim import IdTaken, claim_id
from risnoma.bus.net.keys import Keys
from risnoma.bus.net.session import open_session_or_log
from risnoma.bus.role.core import Every, Rejects, Role
from risnoma.bus.role.options import ConfigFileError, RoleOptions, from_table, parse_role_args, read_toml
from risnoma.bus.role.process import STOP_DEADLINE_S, setup_process
from risnoma.bus.wire.codec import BusDecodeError, decode, encode
from risnoma.bus.wire.messages import Ack, Endpoints, TransitionBatch, Weights
from risnoma.policy.config import LearnerConfig
from risnoma.policy.device import resolve_device
from risnoma.policy.network import build_network, make_explore_policy, make_q_policy
from risnoma.policy.priorities import apex_epsilon
from risnoma.policy.room_config import ConfigError, RoomConfig

log = logging.getLogger("risnoma.actor")
_LOUD_REJECTS = 5  # log the first few rejected messages, then every 100th


@dataclasses.dataclass
class Args(RoleOptions):
    """An actor: steps a batch of rooms with its copy of the Q-network, publishes transitions.
    Example: risnoma actor --config deploy/hosts.toml   (joins a running system with a free id)"""

    id: Annotated[str, tyro.conf.arg(help_behavior_hint="(default: the lowest id no live actor of the run holds)")] = ""
    """this actor's id (0, 1, ...; it sets the Ape-X epsilon); a free one is claimed through liveliness
    (two actors starting at once never get the same one)"""
    actor: ActorConfig = dataclasses.field(default_factory=ActorConfig)


class Actor:
    """One actor's state and loop; `run()` returns the process exit status."""

    def __init__(
        self,
        args: Args,
        room: RoomConfig,
        lcfg: LearnerConfig,
        index: int,
        session: zenoh.Session,
        stop: threading.Event,
    ) -> None:
        self.args, self.cfg, self.room, self.session, self.stop = args, args.actor, room, session, stop
        self.ident = args.id
        self.keys = Keys(args.bus.run)
        self.nvec = tuple(room.nvec)
        self.gamma = lcfg.gamma if self.cfg.gamma is None else self.cfg.gamma
        torch.manual_seed(self.cfg.seed + index)
        self.device = resolve_device(self.cfg.device)
        self.net = build_network(lcfg, room.obs_dim, self.nvec, room.cells).to(self.device)
        self.reference = {k: v.detach().to("cpu", copy=True) for k, v in self.net.state_dict().items()}
        self.env = RoomEnv(room, batch_size=[self.cfg.envs], seed=self.cfg.seed + index, device=self.device)
        self.env.uniform_share = self.cfg.uniform_share
        self.demos: DemoRooms | None = None  # the planner reads the room's state on the CPU
        if self.cfg.demo_envs:
            self.demos = DemoRooms(
                room,
                self.cfg.demo_envs,
                self.cfg.seed + index,
                uniform_share=self.cfg.uniform_share,
                allocation=self.cfg.demo_allocation,
            )
        self.epsilon = apex_epsilon(self.cfg.epsilon, index, self.cfg.max_actors, self.cfg.alpha_eps)
        self.policy, _ = make_explore_policy(
            make_q_policy(self.net), self.env.action_spec, self.epsilon, self.epsilon, 1, mode=self.cfg.explore
        )
        self.version = -1
        self.made = Transitions(self.net, lcfg, self.gamma, self.cfg.batch)  # n-step, priorities, batches
        # Batches are numbered from the start time in microseconds: a restarted actor's seqs lie past
        # its last incarnation's, so the replay tells re-sent batches from new ones by (id, seq).
        self.seq0 = time.time_ns() // 1000
        self.outbox = Outbox(self.cfg.outbox_batches)
        self.resend_check = Every(1.0)
        self.episodes = EpisodeStats(self.cfg.envs)
        self.counts = {
            "sent_transitions": 0,
            "sent_batches": 0,
            # the batch being put when this status was written (0 between batches): a killed
            # incarnation's last status may count it, sent or not (deploy/summary.py settles it)
            "unconfirmed_transitions": 0,
            "env_steps": 0,
            "weights_stale": 0,
            "dropped_transitions": 0,
            "acked_transitions": 0,
            "acked_batches": 0,
            "resent_batches": 0,
            "outbox_waits": 0,
            "refused_batches": 0,
            "refused_transitions": 0,
        }
        self._acks_seen = False
        self.outbox_wait_s = 0.0  # seconds held by a full outbox (backpressure), the wait under way included
        self._waiting_since: float | None = None
        self.endpoints_source = "uniform"
        self.steps_per_s = 0.0
        self.rejects = Rejects(log, loud=_LOUD_REJECTS, every_s=10.0)
        self._learner_restarted = False  # a learner token reappeared: take its next weights
        self.role = Role("actor", self.ident, session, self.keys, args.status_file)

    # ---- weights and endpoints ---------------------------------------------------------

    def _take_weights(self, payload: bytes, source: str) -> None:
        """The version rule: newer than the held version (older ones are stale, ignored) and at
        most `max_version_jump` ahead of it (further is refused and counted); once a learner's
        liveliness token appears again (a restart, perhaps from an older checkpoint) the next
        weights are taken whatever their version, within the same jump from 0."""
        try:
            msg = decode(payload, expected=Weights, reference=self.reference, source=source)
            floor = -1 if self._learner_restarted else self.version
            if msg.version <= floor:
                self.counts["weights_stale"] += 1
                return
            if msg.version > max(floor, 0) + self.cfg.max_version_jump:
                raise ValueError(
                    f"weights version {msg.version} is more than {self.cfg.max_version_jump} ahead of "
                    f"the held version {self.version} (forged, or from another run?)"
                )
            self.net.load_state_dict(msg.state, strict=True)
        except (BusDecodeError, RuntimeError, ValueError) as exc:
            self.rejects("weights", source, exc)
            return
        if self._learner_restarted and msg.version <= self.version:
            log.warning("a restarted learner publishes version %d (held %d): following it", msg.version, self.version)
        self._learner_restarted = False
        if self.version < 0:
            log.info("acting with weights version %d from %s", msg.version, msg.learner_id)
        else:
            log.debug("weights version %d -> %d", self.version, msg.version)
        self.version = msg.version

    def _take_endpoints(self, payload: bytes, source: str) -> None:
        try:
            msg = decode(payload, expected=Endpoints, source=source)
            self.env.set_endpoints(msg.sets)  # (S, X, 4) metres; checked against the room here
            if self.demos is not None:
                self.demos.set_endpoints(msg.sets)
        except (BusDecodeError, ValueError) as exc:
            self.rejects("endpoints", source, exc)
            return
        if self.endpoints_source != "predictor":
            log.info("endpoints: %d candidate sets from the predictor", len(msg.sets))
        self.endpoints_source = "predictor"

    def _take_acks(self, payload: bytes, source: str) -> None:
        try:
            msg = decode(payload, expected=Ack, source=source)
        except BusDecodeError as exc:
            self.rejects("acks", source, exc)
            return
        self._acks_seen = True
        ranges = msg.acked.get(self.ident)
        if ranges:
            batches, transitions = self.outbox.ack(ranges)
            self.counts["acked_batches"] += batches
            self.counts["acked_transitions"] += transitions
            if self.counts["sent_batches"] == 0 and self.outbox.highest_acked >= self.seq0:
                # This id's earlier batches are numbered past our start (a clock set back): go on above them.
                log.warning(
                    "the replay holds batches of actor %s numbered up to %d, past this start (%d): "
                    "numbering from there",
                    self.ident,
                    self.outbox.highest_acked,
                    self.seq0,
                )
                self.seq0 = self.outbox.highest_acked + 1
        refused = msg.refused.get(self.ident)
        if refused:
            batches, transitions = self.outbox.ack(refused)
            if batches:
                self.counts["refused_batches"] += batches
                self.counts["refused_transitions"] += transitions
                log.warning("the replay refused %d batch(es) of this actor (see its log for why): not re-sent", batches)

    def _poll_delivery(self) -> None:
        """Acknowledgements in, and everything unacknowledged re-sent to a replay that (re)appeared."""
        sample = self.acks_sub.try_recv()
        if sample is not None:
            self._take_acks(sample.payload.to_bytes(), str(sample.key_expr))
        while (token := self.replay_up.try_recv()) is not None:
            pending = self.outbox.pending()
            if token.kind == zenoh.SampleKind.PUT and pending:
                log.info(
                    "replay %s is up: re-sending the %d batch(es) it has not acknowledged", token.key_expr, len(pending)
                )
                for _, _, payload in pending:
                    self.publisher.put(payload)
                self.counts["resent_batches"] += len(pending)
        if self.resend_check.due():  # anything lost on the way (sent before the replay's subscriber was known)
            for _, _, payload in self.outbox.stale(time.monotonic(), self.cfg.resend_after_s):
                self.publisher.put(payload)
                self.counts["resent_batches"] += 1

    def _deliver_until(self, done: Callable[[], bool], seconds: float, interruptible: bool) -> None:
        """Take acknowledgements (and re-send) until `done()`, `seconds` passed, or, when
        `interruptible`, a stop signal."""
        deadline = time.monotonic() + seconds
        while not done() and time.monotonic() < deadline and not (interruptible and self.stop.is_set()):
            self._poll_delivery()
            time.sleep(0.02)

    def _wait_for_room(self) -> None:
        """Backpressure: hold the actor while its outbox is full, until acknowledgements free it."""
        self.counts["outbox_waits"] += 1
        started = time.monotonic()
        self._waiting_since = started
        self.role.write_status(self.counters(), force=True)  # a stall shows at once (status file, view)
        while self.outbox.full and not self.stop.is_set():
            self._poll()  # acks, re-sends, and the other channels too, so that none of them fills up
            self.role.write_status(self.counters())  # the seconds waited so far, as often as status is written
            self.stop.wait(0.01)
        self._waiting_since = None
        self.outbox_wait_s += time.monotonic() - started

    def _poll(self) -> None:
        self._poll_delivery()
        while (token := self.learner_up.try_recv()) is not None:
            if token.kind == zenoh.SampleKind.PUT and self.version >= 0:
                log.info("learner %s is up again: its next weights are taken whatever their version", token.key_expr)
                self._learner_restarted = True
        sample = self.weights_sub.try_recv()
        if sample is not None:
            self._take_weights(sample.payload.to_bytes(), str(sample.key_expr))
        sample = self.endpoints_sub.try_recv()
        if sample is not None:
            self._take_endpoints(sample.payload.to_bytes(), str(sample.key_expr))

    def _first_weights(self) -> None:
        timeout = self.cfg.weights_timeout_s
        if timeout == 0:
            log.info("weights_timeout_s = 0: acting with random initial weights (version -1) until weights arrive")
            return
        deadline = time.monotonic() + timeout
        while not self.stop.is_set() and self.version < 0 and (left := deadline - time.monotonic()) > 0:
            self.role.fetch("weights", self.keys.weights(), min(2.0, left), self._take_weights)
            self._poll()
            if self.version < 0:
                self.stop.wait(min(0.2, max(0.0, deadline - time.monotonic())))
        if self.version < 0:
            log.warning(
                "no weights within %g s: acting with random initial weights (version -1) "
                "until the learner publishes some",
                timeout,
            )

    # ---- output ----------------------------------------------------------------------------
    def counters(self) -> dict[str, object]:
        """Everything the status file holds."""
        rate = self.episodes.recent_mean()
        return {
            **self.counts,
            "weights_rejected": self.rejects.by_what["weights"],
            "endpoints_rejected": self.rejects.by_what["endpoints"],
            "episodes": self.episodes.episodes,
            "weights_version": self.version,
            "weights_versions": sorted(self.made.versions),
            "demo_transitions": self.made.demos,
            "recent_sum_rate": None if math.isnan(rate) else rate,
            "steps_per_s": self.steps_per_s,
            "epsilon": self.epsilon,
            "endpoints_source": self.endpoints_source,
            "acks_rejected": self.rejects.by_what["acks"],
            "outbox": len(self.outbox),
            "outbox_wait_s": round(self.outbox_wait_s + self._waited_now(), 3),
        }

    def _waited_now(self) -> float:
        return 0.0 if self._waiting_since is None else time.monotonic() - self._waiting_since

    def _metrics(self) -> None:
        values = self.counters()
        values["weights_versions"] = ",".join(str(v) for v in sorted(self.made.versions))
        self.role.publish_metrics(values)

    def _publish(self, data: TensorDictBase) -> None:
        if self.outbox.full:
            self._wait_for_room()
        seq, n = self.seq0 + self.counts["sent_batches"], int(data.batch_size[0])
        payload = encode(TransitionBatch(data, actor_id=self.ident, seq=seq))
        # Counted before the put, and marked as possibly unsent: a SIGKILL between the two leaves a
        # status that says so either way, and the run's summary settles it by what the replay got.
        self.counts["sent_batches"] += 1
        self.counts["sent_transitions"] += n
        self.counts["unconfirmed_transitions"] = n
        self.role.write_status(self.counters(), force=True)
        self.publisher.put(payload)
        self.outbox.add(seq, n, payload, time.monotonic())
        self.counts["unconfirmed_transitions"] = 0

    # ---- the loop --------------------------------------------------------------------------
    @torch.no_grad()
    def _step(self, td: TensorDictBase) -> TensorDictBase:
        td = self.policy(td)
        out, td = self.env.step_and_maybe_reset(td)
        self.counts["env_steps"] += self.cfg.envs
        self.episodes.update(out["next", "sum_rate"], out["next", "done"])
        self.made.add(out, self.version)  # the step's TensorDict, cut to a transition's keys, is what travels
        if self.demos is not None:
            self.made.add(self.demos.step(), self.version, demo=True)
        for fields in self.made.ready():
            self._publish(fields)
        return td

    def run(self) -> int:
        """Declare everything, act until stopped or `max_steps`, shut down cleanly; returns 0."""
        cfg, keys, role = self.cfg, self.keys, self.role
        with role:
            self.weights_sub = role.subscriber("weights", keys.weights(), zenoh.handlers.RingChannel(1))
            self.endpoints_sub = role.subscriber("endpoints", keys.endpoints(), zenoh.handlers.RingChannel(1))
            self.publisher = role.publisher("transitions", keys.transitions(self.ident))
            # Ring channels: a flood of tokens drops the oldest instead of holding up Zenoh (a full
            # FifoChannel blocks the thread that delivers to this process).
            self.learner_up = role.watch_alive("learner", zenoh.handlers.RingChannel(16))
            self.replay_up = role.watch_alive("replay", zenoh.handlers.RingChannel(16))
            self.acks_sub = role.subscriber("acks", keys.acks(), zenoh.handlers.RingChannel(1))
            role.alive()  # after subscribing: the replay acknowledges a new token at once
            log.info(
                "actor %s: %d rooms (+%d of demonstrations), epsilon %.4g (%s), gamma %g, batch %d, network %s (%s)",
                self.ident,
                cfg.envs,
                cfg.demo_envs,
                self.epsilon,
                cfg.explore,
                self.gamma,
                cfg.batch,
                list(self.net.nvec),
                "dueling" if self.net.dueling else "plain",
            )
            role.fetch("endpoints", keys.endpoints(), cfg.endpoints_timeout_s, self._take_endpoints)
            if self.endpoints_source == "uniform":
                log.info("no endpoints from the predictor: drawing endpoints uniformly in the bands")
            self._first_weights()
            # The replay acknowledges every second: one ack says whether this id's earlier batches
            # are numbered past this start (a clock set back), before anything is numbered.
            self._deliver_until(lambda: self._acks_seen, 1.5, interruptible=True)
            td = self.env.reset()
            steps = 0
            metrics, last_steps = Every(cfg.metrics_every_s), 0
            role.write_status(self.counters(), force=True)
            while not self.stop.is_set() and not (cfg.max_steps and steps >= cfg.max_steps):
                if steps % cfg.sync_every_steps == 0:
                    self._poll()
                td = self._step(td)
                steps += 1
                then = metrics.last
                if metrics.due():
                    self.steps_per_s = (self.counts["env_steps"] - last_steps) / (metrics.last - then)
                    last_steps = self.counts["env_steps"]
                    self._metrics()
                    role.write_status(self.counters())
            self.counts["dropped_transitions"] = self.made.unsent(cfg.envs, cfg.demo_envs)  # batch and windows
            # What is published is acknowledged before we go (when a replay acknowledges at all).
            self._deliver_until(lambda: not (len(self.outbox) and self._acks_seen), cfg.ack_wait_s, interruptible=False)
            if len(self.outbox):
                log.warning("stopping with %d batch(es) the replay has not acknowledged", len(self.outbox))
            why = "stop signal" if self.stop.is_set() else f"max_steps={cfg.max_steps}"
            log.info(
                "stopping (%s): sent %d transitions in %d batches, dropped %d unfinished (batch, n-step windows), "
                "%d episodes, "
                "weights versions %s, recent sum-rate %.4g",
                why,
                self.counts["sent_transitions"],
                self.counts["sent_batches"],
                self.counts["dropped_transitions"],
                self.episodes.episodes,
                sorted(self.made.versions),
                self.episodes.recent_mean(),
            )
            self._metrics()
            role.write_status(self.counters(), final=True)
            time.sleep(cfg.linger_s)
        return 0


def is_plain_id(ident: str) -> bool:
    """An actor id as `--id` takes it: a non-negative integer in ASCII digits, no sign, no leading zero."""
    return ident.isascii() and ident.isdigit() and str(int(ident)) == ident


def main(argv: list[str]) -> int:
    """`risnoma actor [flags]`: run one actor until stopped; 0 on a clean stop, 1 if the bus is
    unreachable, 2 on a bad configuration."""
    args = parse_role_args(Args, argv, prog="risnoma actor", section="actor")
    stop = setup_process("actor", args.id or "?", args.threads, stop_deadline_s=STOP_DEADLINE_S["actor"])
    if args.id and not is_plain_id(args.id):
        log.error(
            "actor id %r must be a non-negative integer without leading zeros (it sets the Ape-X epsilon); "
            "leave --id out to take a free one",
            args.id,
        )
        return 2
    try:
        data = read_toml(args.config)
        room = RoomConfig.from_dict(data.get("room", {}))
        lcfg = from_table(LearnerConfig, data.get("learner", {}), "learner")
        resolve_device(args.actor.device)
    except (ConfigError, ConfigFileError, ValueError, TypeError) as exc:
        log.error("bad configuration: %s", exc)
        return 2
    session = open_session_or_log(args.bus, log, "actor")
    if session is None:
        return 1
    try:
        try:  # held for the actor's whole life: the token goes with the session
            args.id, _claim = claim_id(
                session, Keys(args.bus.run), "actor", args.id or None, wait_s=args.actor.id_wait_s
            )
        except (IdTaken, RuntimeError) as exc:
            log.error("%s", exc)
            return 2
        index = int(args.id)
        if index >= args.actor.max_actors:
            log.warning(
                "actor id %d >= max_actors %d: it explores like actor %d (the smallest epsilon)",
                index,
                args.actor.max_actors,
                args.actor.max_actors - 1,
            )
        return Actor(args, room, lcfg, index, session, stop).run()
    finally:
        session.close()
