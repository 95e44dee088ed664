"""`risnoma replay` as a real process behind a router-mode session: ingest, reject, demand, priorities,
shutdown checkpoint and restore."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
import zenoh
from forked import Role

from risnoma.bus.net.keys import Keys, qos
from risnoma.bus.net.session import BusConfig, open_session
from risnoma.bus.role.options import read_status
from risnoma.bus.testing import free_port, transition_batch
from risnoma.bus.wire.codec import decode, encode
from risnoma.bus.wire.messages import Ack, Demand, PriorityUpdate, RunDims, SampleBatch

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker

RUN = "rt"
KEYS = Keys(RUN)
DIMS = RunDims()  # the default room's dimensions (no --config)


def _wait(pred: Callable[[], object], timeout: float = 30.0, what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def bus() -> Iterator[tuple[str, zenoh.Session]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(BusConfig(mode="router", connect=[], listen=[endpoint]))
    client = open_session(BusConfig(connect=[endpoint], connect_timeout_s=5.0, run=RUN))
    yield endpoint, client
    client.close()
    router.close()


class Replay:
    """Starts and always stops `risnoma replay` subprocesses."""

    def __init__(self, endpoint: str, tmp: Path) -> None:
        self.endpoint, self.tmp = endpoint, tmp
        self.procs: list[Role] = []
        self.status_file = tmp / "replay.json"
        self.ckpt = tmp / "ckpt"

    def start(self, session: zenoh.Session, *flags: str) -> Role:
        self.status_file.unlink(missing_ok=True)
        cmd = [
            "replay",
            "--connect",
            self.endpoint,
            "--run",
            RUN,
            "--status-file",
            str(self.status_file),
            "--checkpoint-dir",
            str(self.ckpt),
            "--min-size",
            "32",
            "--batch-size",
            "16",
            "--samples-per-insert",
            "4",
            "--error-buffer",
            "64",
            "--capacity",
            "1000",
            "--seed",
            "0",
            *flags,
        ]
        proc = Role(cmd, self.tmp / f"replay-{len(self.procs)}.log")  # forked (tests/forked.py)
        self.procs.append(proc)

        def alive() -> bool:
            assert proc.poll() is None, f"replay exited early: {self.log(proc)}"
            return any(r.ok for r in session.liveliness().get(KEYS.alive("replay", "0"), timeout=1.0))

        _wait(alive, what="the replay's liveliness token")
        return proc

    def log(self, proc: Role) -> str:
        return proc.output()

    def status(self) -> dict[str, Any]:
        doc = read_status(self.status_file)
        return doc["counters"] if doc else {}

    def stop(self, proc: Role) -> int:
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGUSR1)  # every thread's stack into the log, then fail with it
            time.sleep(2)
            raise AssertionError(f"replay did not stop within 60 s of SIGTERM:\n{self.log(proc)}") from None
        assert code == 0, f"replay exited with {code} (past its stop deadline: stacks below):\n{self.log(proc)}"
        return code

    def kill_all(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=30)


@pytest.fixture
def replay(bus: tuple[str, zenoh.Session], tmp_path: Path) -> Iterator[Replay]:
    r = Replay(bus[0], tmp_path)
    try:
        yield r
    finally:
        r.kill_all()


def test_replay_process(bus: tuple[str, zenoh.Session], replay: Replay) -> None:
    _, client = bus
    proc = replay.start(client)
    pubs = {a: client.declare_publisher(KEYS.transitions(a), **qos("transitions")) for a in ("a0", "a1", "x")}
    demand = client.declare_publisher(KEYS.demand("l0"), **qos("demand"))
    prios = client.declare_publisher(KEYS.priorities(), **qos("priorities"))
    batches = client.declare_subscriber(KEYS.batches("l0"))
    _wait(lambda: all(p.matching_status.matching for p in (*pubs.values(), demand, prios)), what="matching")

    sent = {"a0": 0, "a1": 0}
    for seq in range(5):
        for actor, n in (("a0", 16), ("a1", 8)):
            pubs[actor].put(encode(transition_batch(n, DIMS, seed=seq * 7 + n, actor_id=actor, seq=seq)))
            sent[actor] += n
    bad_dims = transition_batch(4, RunDims(obs_dim=5), actor_id="x")
    garbage = [b"\x00garbage", b'{"schema": "risnoma.TransitionBatch", "version": 1}', encode(bad_dims)]
    for data in garbage:
        pubs["x"].put(data)
    status = _wait(
        lambda: (s := replay.status()).get("rejected") == len(garbage) and s.get("inserts") == sum(sent.values()) and s,
        what="all transitions counted",
    )
    assert status["accepted_by_actor"] == sent
    assert status["rejected_by_source"] == {KEYS.transitions("x"): len(garbage)}
    assert status["stored"] == status["size"] == 120 and status["batches_sent"] == 0

    demand.put(b"not a demand")  # bad control messages are counted apart from transitions
    demand.put(encode(Demand("l0", 3)))
    got = [_wait(batches.try_recv, what=f"batch {i}") for i in range(3)]
    decoded = [decode(s.payload.to_bytes(), expected=SampleBatch, dims=DIMS, source=str(s.key_expr)) for s in got]
    assert [b.seq for b in decoded] == [0, 1, 2] and all(len(b) == 16 and b.learner_id == "l0" for b in decoded)
    assert all(((b.priority_weight > 0) & (b.priority_weight <= 1)).all() and (b.index < 120).all() for b in decoded)
    status = _wait(lambda: (s := replay.status()).get("batches_sent") == 3 and s, what="batches_sent == 3")
    assert status["credits"] == 0 and status["samples"] == 48
    assert status["rejected_control"] == 1 and status["rejected"] == len(garbage)
    assert status["rejected_by_source"][KEYS.demand("l0")] == 1

    index = decoded[0].index
    prios.put(encode(PriorityUpdate(index, torch.full(index.shape, 5.0), "l0")))
    _wait(lambda: replay.status().get("priority_updates") == len(index), what="priority updates applied")

    # the rate limiter: 4 samples per insert + 64 -> at most (4 * 120 + 64) / 16 = 34 batches in all
    demand.put(encode(Demand("l0", 100)))
    status = _wait(lambda: (s := replay.status()).get("batches_sent") == 34 and s, what="the limiter's bound")
    assert status["credits"] == 69 and status["ratio_ok"]

    assert replay.stop(proc) == 0
    final = read_status(replay.status_file)
    assert final is not None and final["final"] and final["counters"]["stored"] == 120
    assert (replay.ckpt / "state.json").exists()
    for p in (*pubs.values(), demand, prios):
        p.undeclare()
    batches.undeclare()

    proc2 = replay.start(client)
    status = _wait(lambda: (s := replay.status()).get("restored") is not None and s, what="restarted status")
    assert status["restored"] == status["size"] == 120
    assert status["limiter_inserts"] == 120 and status["limiter_samples"] == 34 * 16
    assert "restored 120 transitions" in replay.log(proc2)
    assert replay.stop(proc2) == 0
    assert json.loads((replay.ckpt / "state.json").read_text())["size"] == 120


def test_bad_flag_value_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    from risnoma.replay.service import main

    with pytest.raises(SystemExit) as exc:
        main(["--capacity", "0"])
    assert exc.value.code == 2
    assert "capacity (0) and batch_size (128) must be > 0" in capsys.readouterr().err


def test_a_killed_replay_loses_nothing_it_acknowledged(bus: tuple[str, zenoh.Session], replay: Replay) -> None:
    """At least once: an actor-like client keeps every batch until the replay acknowledges it and
    re-sends the rest after each restart; the replay is SIGKILLed at random moments, three times.
    In the end every (actor, seq) sent is stored exactly once (re-sent ones dropped as duplicates),
    and a priority set before a kill, and the limiter's counters, come back from the log."""
    import random

    from risnoma.replay.buffer import PrioritizedReplay
    from risnoma.replay.config import ReplayConfig

    _, client = bus
    rng = random.Random(7)
    acked: dict[str, list[list[int]]] = {}
    client.declare_subscriber(KEYS.acks(), lambda s: acked.update(decode(s.payload.to_bytes(), expected=Ack).acked))
    pub = client.declare_publisher(KEYS.transitions("a"), **qos("transitions"))
    prios = client.declare_publisher(KEYS.priorities(), **qos("priorities"))
    demand = client.declare_publisher(KEYS.demand("l0"), **qos("demand"))
    base = time.time_ns() // 1000
    outbox: dict[int, bytes] = {}
    sent = 0

    def forget_acked() -> None:
        for lo, hi in acked.get("a", []):
            for seq in [s for s in outbox if lo <= s <= hi]:
                del outbox[seq]

    def send(n: int) -> None:
        nonlocal sent
        for _ in range(n):
            seq = base + sent
            outbox[seq] = encode(transition_batch(8, DIMS, seed=sent, actor_id="a", seq=seq))
            pub.put(outbox[seq])
            sent += 1
            time.sleep(rng.uniform(0, 0.01))
        forget_acked()

    proc = replay.start(client)
    for kill in range(3):
        send(15)
        if kill == 0:  # item key 0 gets a priority of its own, and a learner samples some batches
            _wait(lambda: replay.status().get("inserts", 0) >= 40, what="inserts before the priority")
            prios.put(encode(PriorityUpdate(torch.tensor([0]), torch.tensor([77.0]), "l0")))
            demand.put(encode(Demand("l0", 2)))
            _wait(lambda: replay.status().get("batches_sent") == 2, what="two batches sampled")
            time.sleep(0.5)  # past the next fsync
        time.sleep(rng.uniform(0, 0.3))
        proc.kill()  # SIGKILL: no checkpoint, no drain, no last ack
        proc.wait(timeout=30)
        send(5)  # into the void: nobody holds these until the restarted replay gets them re-sent
        proc = replay.start(client)
        _wait(lambda: pub.matching_status.matching, what="the new replay's subscriber")
        for data in list(outbox.values()):  # what the actor does when the replay's token reappears
            pub.put(data)
        for seq in range(base, base + 3):  # and batches acknowledged long ago, as if their ack was missed
            pub.put(encode(transition_batch(8, DIMS, seed=seq - base, actor_id="a", seq=seq)))
        _wait(lambda: (forget_acked(), not outbox)[1], what="every batch acknowledged after the restart")
    status = _wait(
        lambda: (s := replay.status()).get("inserts") == 8 * sent and s, what="the status after the last restart"
    )
    assert status["accepted_by_actor"] == {"a": 8 * sent} and status["stored"] == 8 * sent, status
    assert status["limiter_inserts"] == 8 * sent and status["limiter_samples"] == 2 * 16
    assert status["duplicates_by_actor"]["a"] >= 9 and status["log_replayed"] > 0
    assert replay.stop(proc) == 0
    buf = PrioritizedReplay(ReplayConfig(capacity=1000, min_size=32, batch_size=16), DIMS)
    buf.load(replay.ckpt)
    assert len(buf) == 8 * sent and abs(float(buf.priorities(torch.tensor([0]))[0]) - 77.0) < 1e-3


def test_a_refused_batch_is_acknowledged_as_refused(bus: tuple[str, zenoh.Session], replay: Replay) -> None:
    """A batch the replay receives and refuses (wrong shapes) is named in its acknowledgements as
    refused, so that its actor does not keep it (and stall on a full outbox) waiting for an ack."""
    from risnoma.bus.wire.messages import Ack

    _, client = bus
    last: list[Ack] = []
    client.declare_subscriber(KEYS.acks(), lambda s: last.append(decode(s.payload.to_bytes(), expected=Ack)))
    replay.start(client)
    pub = client.declare_publisher(KEYS.transitions("b"), **qos("transitions"))
    _wait(lambda: pub.matching_status.matching, what="the replay's subscriber")
    seq = time.time_ns() // 1000
    pub.put(encode(transition_batch(8, DIMS, actor_id="b", seq=seq)))  # taken
    pub.put(encode(transition_batch(4, RunDims(obs_dim=5), actor_id="b", seq=seq + 1)))  # refused: wrong shapes
    # The refusal is named at once, the taken batch once the log's fsync holds it: wait for both.
    ack = _wait(
        lambda: next((a for a in reversed(last) if a.refused.get("b") and a.acked.get("b")), None),
        what="an ack naming the refusal and the batch taken",
    )
    assert ack.acked["b"] == [[seq, seq]] and ack.refused["b"] == [[seq + 1, seq + 1]]


def test_an_actor_that_appears_is_acknowledged_at_once(bus: tuple[str, zenoh.Session], replay: Replay) -> None:
    """An actor waits for one acknowledgement before it numbers its first batch: the replay sends
    one when an actor's liveliness token appears, not only on its periodic repeat (an hour here)."""
    _, client = bus
    acks: list[Ack] = []
    client.declare_subscriber(KEYS.acks(), lambda s: acks.append(decode(s.payload.to_bytes(), expected=Ack)))
    proc = replay.start(client, "--ack-every-s", "3600")
    _wait(lambda: acks, what="the replay's first acknowledgement")
    quiet = len(acks)  # nothing changes from here on but the token
    token = client.liveliness().declare_token(KEYS.alive("actor", "7"))
    _wait(lambda: len(acks) > quiet, what="an acknowledgement for the new actor's token")
    token.undeclare()
    replay.stop(proc)
