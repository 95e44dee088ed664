"""The learner as a real process, fed by a plain Zenoh client standing in for the replay: garbage,
another room's shapes and a message of another schema on its batches key are counted and
dropped, every good batch is trained on and its priorities come back, and it stops cleanly on
SIGTERM."""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
import zenoh
from forked import Role

from risnoma.bus.net.keys import Keys
from risnoma.bus.net.session import BusConfig, open_session
from risnoma.bus.role.options import read_status
from risnoma.bus.testing import free_port, transition_batch
from risnoma.bus.wire.codec import decode, encode
from risnoma.bus.wire.messages import PriorityUpdate, RunDims, SampleBatch

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker

DIMS = RunDims(23, (8, 8, 8, 8, 5, 5, 5, 4, 4, 4))
RUN = "learnertest"
KEYS = Keys(RUN)


@pytest.fixture
def router() -> Iterator[tuple[int, zenoh.Session]]:
    port = free_port()
    session = open_session(BusConfig(mode="router", connect=[], listen=[f"tcp/127.0.0.1:{port}"]))
    yield port, session
    session.close()


def _counters(status: Path) -> dict:
    doc = read_status(status)
    return doc["counters"] if doc else {}


def _wait(pred, proc: Role, timeout: float = 60.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not pred():
        assert proc.poll() is None, f"the learner exited with {proc.returncode}:\n{proc.output()}"
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def _sample_batch(seq: int, dims: RunDims = DIMS) -> bytes:
    batch = transition_batch(16, dims, seed=seq, actor_id="replay0", seq=seq)
    return encode(SampleBatch(batch, torch.arange(16) + 100 * seq, torch.ones(16), "0", seq))


def test_the_learner_trains_on_good_batches_and_drops_the_rest(router, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    port, session = router
    priorities: list[PriorityUpdate] = []
    session.declare_subscriber(
        KEYS.priorities(), lambda s: priorities.append(decode(s.payload.to_bytes(), expected=PriorityUpdate))
    )
    status = tmp_path / "learner.json"
    proc = Role(  # forked (tests/forked.py)
        [
            "learner",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--run",
            RUN,
            "--status-file",
            str(status),
            "--out",
            str(tmp_path / "out"),
            "--eval-episodes",
            "1",
        ],
        tmp_path / "learner.log",
    )
    try:
        _wait(lambda: any(r.ok for r in session.liveliness().get(KEYS.alive("learner", "0"), timeout=1.0)), proc)
        key = KEYS.batches("0")
        bad = [
            b"not a message at all",
            _sample_batch(90, RunDims(5, (3, 2))),  # shapes of another room
            encode(transition_batch(16, DIMS)),
        ]  # a valid message of another schema
        for payload in bad:
            session.put(key, payload)
        for seq in range(6):
            session.put(key, _sample_batch(seq))
        _wait(lambda: _counters(status).get("updates", 0) >= 6 and len(priorities) >= 6, proc)
        counters = _counters(status)
        assert counters["batches_rejected"] == len(bad) and counters["batches_received"] == 6
        assert sorted(int(p.index[0]) for p in priorities) == [100 * seq for seq in range(6)]
        assert all(torch.isfinite(p.priority).all() and (p.priority > 0).all() for p in priorities)
    finally:
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=60)
    assert code == 0
