"""The actor as a real process on a router-mode session: weights by get and by put, garbage weights
rejected, every batch decodes, and the count received equals the status file's sent_transitions."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch
import zenoh
from forked import Role, run

from risnoma.actors.actor import is_plain_id
from risnoma.bus.net.keys import Keys, qos
from risnoma.bus.net.session import BusConfig, open_session
from risnoma.bus.role.options import read_status
from risnoma.bus.testing import free_port
from risnoma.bus.wire.codec import decode, encode
from risnoma.bus.wire.messages import Endpoints, RunDims, TransitionBatch, Weights
from risnoma.policy.config import LearnerConfig
from risnoma.policy.network import BranchingQNet
from risnoma.policy.room_config import RoomConfig

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker

DIMS = RunDims(23, (8, 8, 8, 8, 5, 5, 5, 4, 4, 4))
RUN = "actortest"
KEYS = Keys(RUN)


class Bus:
    """A router-mode session for the test, collecting every transitions sample with a trivial callback."""

    def __init__(self) -> None:
        self.port = free_port()
        self.session = open_session(BusConfig(mode="router", connect=[], listen=[f"tcp/127.0.0.1:{self.port}"]))
        self.samples: list[zenoh.Sample] = []
        self.procs: list[Role] = []
        self.sub = self.session.declare_subscriber(KEYS.transitions_all(), self.samples.append)

    def actor(self, tmp: Path, *flags: str) -> tuple[Role, Path]:
        status = tmp / "actor.json"
        cmd = [
            "actor",
            "--connect",
            f"tcp/127.0.0.1:{self.port}",
            "--run",
            RUN,
            "--status-file",
            str(status),
            "--envs",
            "4",
            "--batch",
            "32",
            "--connect-timeout-s",
            "10",
            *flags,
        ]
        proc = Role(cmd, tmp / "actor.log")  # forked from the tests' fork server (tests/forked.py)
        self.procs.append(proc)
        return proc, status


@pytest.fixture
def bus() -> Iterator[Bus]:
    b = Bus()
    yield b
    for proc in b.procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
    b.sub.undeclare()
    b.session.close()


def _wait(pred: Callable[[], bool], timeout: float, proc: Role | None = None) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        if proc is not None and proc.poll() is not None:
            return pred()
        time.sleep(0.05)
    return False


def _counters(status: Path) -> dict:
    doc = read_status(status)
    return doc["counters"] if doc else {}


def _weights(version: int, seed: int) -> bytes:
    cfg = LearnerConfig()
    torch.manual_seed(seed)
    net = BranchingQNet(DIMS.obs_dim, DIMS.nvec, cfg.hidden, cfg.dueling)
    return encode(Weights(version, {k: v.clone() for k, v in net.state_dict().items()}, "testlearner"))


def _decoded(samples: list[zenoh.Sample]) -> list[TransitionBatch]:
    return [
        decode(s.payload.to_bytes(), expected=TransitionBatch, dims=DIMS, source=str(s.key_expr)) for s in list(samples)
    ]


def _serve(session: zenoh.Session, key: str, payload: bytes, stop: threading.Event) -> zenoh.Queryable:
    """A queryable answering every get on `key` with `payload`, served from a thread (not a callback)."""
    queryable = session.declare_queryable(key)

    def loop() -> None:
        while not stop.is_set():
            query = queryable.try_recv()
            if query is None:
                time.sleep(0.01)
                continue
            query.reply(key, payload)
            query.drop()

    threading.Thread(target=loop, daemon=True).start()
    return queryable


def test_actor_follows_weights_rejects_garbage_and_counts_exactly(bus: Bus, tmp_path: Path) -> None:
    stop = threading.Event()
    from risnoma.actors.room import RoomEnv

    sets = RoomEnv(RoomConfig.from_dict({}), batch_size=[1]).draw_endpoint_sets(3).tolist()
    queryables = [
        _serve(bus.session, KEYS.weights(), _weights(1, 1), stop),
        _serve(bus.session, KEYS.endpoints(), encode(Endpoints(sets, {"model": "test"})), stop),
    ]
    try:
        proc, status = bus.actor(tmp_path, "--max-steps", "1000000", "--weights-timeout-s", "20")

        def acting_with_v1() -> bool:
            c = _counters(status)
            return c.get("weights_version") == 1 and c.get("sent_batches", 0) >= 2

        assert _wait(acting_with_v1, 40, proc), f"actor never acted with version 1: {_counters(status)}"
        put = dict(**qos("weights", for_put=True))
        bad_shape = encode(Weights(5, {"heads.weight": torch.zeros(3, 3)}, "testlearner"))
        for garbage in (b"not a weights message", bad_shape):
            n = _counters(status).get("weights_rejected", 0)
            assert _wait(
                lambda garbage=garbage, n=n: (
                    bus.session.put(KEYS.weights(), garbage, **put),
                    time.sleep(0.3),
                    _counters(status)["weights_rejected"] > n,
                )[-1],
                20,
                proc,
            ), "garbage not rejected"
        after_garbage = _counters(status)
        assert after_garbage["weights_version"] == 1
        assert _wait(lambda: _counters(status)["sent_batches"] > after_garbage["sent_batches"] + 2, 20, proc)
        assert _wait(
            lambda: (
                bus.session.put(KEYS.weights(), _weights(2, 2), **put),
                time.sleep(0.3),
                _counters(status)["weights_version"] == 2,
            )[-1],
            20,
            proc,
        ), "version 2 not taken"
        assert _wait(lambda: 2 in {int(v) for b in _decoded(bus.samples) for v in b.data["weights_version"]}, 20, proc)
        # An outsider's weights with a version far ahead (the freeze attack): refused, counted.
        n = _counters(status)["weights_rejected"]
        assert _wait(
            lambda: (
                bus.session.put(KEYS.weights(), _weights(10**9, 9), **put),
                time.sleep(0.3),
                _counters(status)["weights_rejected"] > n,
            )[-1],
            20,
            proc,
        ), "forged version taken"
        assert _counters(status)["weights_version"] == 2
        assert _wait(
            lambda: (
                bus.session.put(KEYS.weights(), _weights(3, 3), **put),
                time.sleep(0.3),
                _counters(status)["weights_version"] == 3,
            )[-1],
            20,
            proc,
        ), "real version 3 not taken"
        # A learner that restarts from an older checkpoint (its token appears again): followed.
        token = bus.session.liveliness().declare_token(KEYS.alive("learner", "0"))
        try:
            assert _wait(
                lambda: (
                    bus.session.put(KEYS.weights(), _weights(1, 4), **put),
                    time.sleep(0.3),
                    _counters(status)["weights_version"] == 1,
                )[-1],
                20,
                proc,
            ), "restarted learner ignored"
        finally:
            token.undeclare()
        proc.send_signal(signal.SIGINT)
        out = proc.communicate(timeout=30)[0]
    finally:
        stop.set()
        for q in queryables:
            q.undeclare()
    assert proc.returncode == 0, out
    final = read_status(status)
    assert final is not None and final["final"], out
    c = final["counters"]
    assert _wait(lambda: sum(len(b) for b in _decoded(bus.samples)) >= c["sent_transitions"], 10)
    # No replay acknowledges here: every batch came once, and again every resend_after_s (counted).
    received = _decoded(bus.samples)
    assert len(received) == c["sent_batches"] + c["resent_batches"] and c["acked_batches"] == 0
    batches = list({b.seq: b for b in received}.values())
    assert sum(len(b) for b in batches) == c["sent_transitions"] and len(batches) == c["sent_batches"]
    assert all(len(b) == 32 and b.actor_id == "0" for b in batches)
    seqs = sorted(b.seq for b in batches)  # numbered from the start time in microseconds, one by one
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and abs(seqs[0] / 1e6 - time.time()) < 600
    assert c["weights_rejected"] >= 3 and c["weights_version"] == 1  # the restarted learner's
    assert {1, 2, 3} <= set(c["weights_versions"]) and 10**9 not in c["weights_versions"]
    assert {int(v) for b in batches for v in b.data["weights_version"]} == set(c["weights_versions"])
    assert all(bool((b.data["priority"] > 0).all()) for b in batches)
    assert c["endpoints_rejected"] == 0 and c["endpoints_source"] == "predictor" and c["epsilon"] == pytest.approx(0.4)
    assert "stop signal" in out


def test_actor_without_learner_or_predictor_runs_to_max_steps(bus: Bus, tmp_path: Path) -> None:
    proc, status = bus.actor(
        tmp_path,
        "--max-steps",
        "50",
        "--weights-timeout-s",
        "0",
        "--id",
        "2",
        "--max-actors",
        "3",
        "--endpoints-timeout-s",
        "0.2",
    )
    out = proc.communicate(timeout=60)[0]
    assert proc.returncode == 0, out
    c = read_status(status)["counters"]  # type: ignore[index]
    assert c["env_steps"] == 200 and c["sent_transitions"] == 192 and c["dropped_transitions"] == 8
    assert _wait(lambda: len(bus.samples) >= c["sent_batches"], 10)
    batches = _decoded(bus.samples)
    assert sum(len(b) for b in batches) == 192
    assert all(bool((b.data["weights_version"] == -1).all()) for b in batches)
    assert c["weights_versions"] == [-1] and c["endpoints_source"] == "uniform"
    assert c["epsilon"] == pytest.approx(0.4**8)
    assert out.count("drawing endpoints uniformly") == 1 and "random initial weights" in out


def test_actor_demonstration_rooms_send_flagged_planner_transitions(bus: Bus, tmp_path: Path) -> None:
    """`--demo-envs 2` beside 4 rooms, `[learner] n_steps = 3`: every step adds 2 transitions
    flagged `demo`, in the same batches, counted apart, their initial priorities raised by
    `[learner] demo_priority`; the actor's own rooms' transitions stay unflagged; transitions span
    up to 3 steps."""
    config = tmp_path / "system.toml"
    config.write_text("[learner]\ndemo_priority = 10000.0\nn_steps = 3\n")
    proc, status = bus.actor(
        tmp_path,
        "--config",
        str(config),
        "--demo-envs",
        "2",
        "--max-steps",
        "20",
        "--batch",
        "8",
        "--weights-timeout-s",
        "0",
        "--endpoints-timeout-s",
        "0.2",
    )
    out = proc.communicate(timeout=90)[0]
    assert proc.returncode == 0, out
    c = read_status(status)["counters"]  # type: ignore[index]
    # n_steps 3: each room's last 3 steps wait in the n-step window and are dropped at the stop
    assert c["env_steps"] == 80 and c["demo_transitions"] == 34, c
    assert c["sent_transitions"] == 96 and c["sent_transitions"] + c["dropped_transitions"] == 120, c  # every step
    assert _wait(lambda: len(bus.samples) >= c["sent_batches"], 10)
    batches = _decoded(bus.samples)
    assert sum(int(b.data["demo"].sum()) for b in batches) + sum(int((~b.data["demo"]).sum()) for b in batches) == 96
    steps = torch.cat([b.data["steps_to_next_obs"] for b in batches])
    assert int(steps.min()) >= 1 and int(steps.max()) == 3  # k = 3 inside an episode, less at its end
    assert all(bool((b.data["priority"][b.data["demo"]] >= 1e4).all()) for b in batches)
    assert all(bool((b.data["priority"][~b.data["demo"]] < 1e4).all()) for b in batches)
    assert "(+2 of demonstrations)" in out


def test_actor_builds_the_network_of_the_learner_table_cell_embedding_included(bus: Bus, tmp_path: Path) -> None:
    config = tmp_path / "system.toml"
    config.write_text(
        "[actor]\nenvs = 2\nbatch = 8\nmax_steps = 20\nweights_timeout_s = 20.0\n"
        '[learner]\nalgo = "dqn"\nhidden = [32]\ncell_embedding = 4\n'
    )
    torch.manual_seed(3)
    net = BranchingQNet(DIMS.obs_dim, DIMS.nvec, (32,), dueling=False, cells=RoomConfig().cells, embed=4)
    stop = threading.Event()
    queryable = _serve(
        bus.session,
        KEYS.weights(),
        encode(Weights(7, {k: v.clone() for k, v in net.state_dict().items()}, "l0")),
        stop,
    )
    try:
        proc, status = bus.actor(tmp_path, "--config", str(config), "--envs", "2", "--batch", "8")
        out = proc.communicate(timeout=60)[0]
    finally:
        stop.set()
        queryable.undeclare()
    assert proc.returncode == 0, out
    c = read_status(status)["counters"]  # type: ignore[index]
    assert c["weights_versions"] == [7] and c["weights_rejected"] == 0, out
    assert c["sent_transitions"] == 40 and c["sent_batches"] == 5 and c["dropped_transitions"] == 0
    assert _wait(lambda: len(bus.samples) >= 5, 10)
    assert all(bool((b.data["weights_version"] == 7).all()) for b in _decoded(bus.samples))


def test_actor_exits_1_when_the_bus_is_unreachable(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = run(["actor", "--connect", endpoint, "--connect-timeout-s", "0.5", "--id", "1"], tmp_path / "a.log", 60)
    assert proc.returncode == 1
    assert f"could not reach a zenoh router or peer at {endpoint}" in proc.output() and "actor/1" in proc.output()


def test_two_actors_started_at_once_without_ids_take_distinct_ones(bus: Bus, tmp_path: Path) -> None:
    started = [
        bus.actor(tmp_path / name, "--max-steps", "20", "--weights-timeout-s", "0", "--endpoints-timeout-s", "0.2")
        for name in ("a", "b")
        if (tmp_path / name).mkdir() is None
    ]
    outs = [proc.communicate(timeout=90)[0] for proc, _ in started]
    assert all(proc.returncode == 0 for proc, _ in started), outs
    counters = [read_status(status)["counters"] for _, status in started]  # type: ignore[index]
    assert sorted(c["epsilon"] for c in counters) == pytest.approx([0.4**2, 0.4])  # ids 0 and 1 of M = 8
    assert _wait(lambda: len(bus.samples) >= sum(c["sent_batches"] for c in counters), 10)
    assert {str(s.key_expr) for s in bus.samples} == {KEYS.transitions("0"), KEYS.transitions("1")}


def test_actor_refuses_an_id_another_live_actor_holds(bus: Bus, tmp_path: Path) -> None:
    holder = bus.session.liveliness().declare_token(KEYS.claim("actor", "4", "someoneelse"))
    proc, _ = bus.actor(tmp_path, "--id", "4", "--max-steps", "5", "--weights-timeout-s", "0", "--id-wait-s", "1")
    out = proc.communicate(timeout=90)[0]
    assert proc.returncode == 2 and "actor id 4 is held by another live actor" in out
    holder.undeclare()


def test_actor_refuses_an_id_that_is_not_a_plain_number(tmp_path: Path) -> None:
    """The rule, on every kind of bad id, then one actor process refusing one (exit 2, the rule named)."""
    assert all(is_plain_id(ok) for ok in ("0", "1", "7", "12"))
    assert not any(is_plain_id(bad) for bad in ("-1", "07", "00", "²", "٣", "a", "1.0", " 1", "+1"))
    proc = run(["actor", "--id", "07", "--connect-timeout-s", "1"], tmp_path / "a.log", 120)
    assert proc.returncode == 2 and "must be a non-negative integer" in proc.output()
