"""The predictor service over Zenoh on localhost: a router-mode session on a free port, scouting off.

The service runs as a real subprocess (`python -m deploy.cli predictor ...`) with a tiny model;
it must publish its Endpoints, answer a `get`, answer malformed requests with an error reply and
keep running, declare its liveliness token and publish metrics.
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from bus.codec import decode
from bus.keys import Keys
from bus.messages import Endpoints, Metrics
from bus.session import BusConfig, open_session
from bus.testing import free_port
from predictor.endpoints import endpoints_to_tensordict
from predictor.snap import check

ROOT = Path(__file__).resolve().parents[1]
RUN = "predtest"
KEYS = Keys(RUN)
N = 20
FAST_FLAGS = ["--n", str(N), "--seed", "1", "--retries", "0", "--p", "1", "--d", "0", "--q", "0",
              "--epochs", "15", "--metrics-every-s", "0.3"]


@pytest.fixture()
def router() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(BusConfig(mode="router", listen=[endpoint], connect=[]))
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture()
def client(router: str) -> Iterator[zenoh.Session]:
    session = open_session(BusConfig(mode="client", connect=[router], run=RUN))
    try:
        yield session
    finally:
        session.close()


@pytest.fixture()
def start_service(router: str, tmp_path: Path) -> Iterator[Callable[[], subprocess.Popen]]:
    procs: list[subprocess.Popen] = []
    log = open(tmp_path / "predictor.log", "w")  # a file, not a pipe: a full pipe would block the service

    def start() -> subprocess.Popen:
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "predictor", "--connect", router, "--run", RUN, *FAST_FLAGS],
            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, text=True))
        return procs[-1]

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    log.close()


def _get(session: zenoh.Session, selector: str, payload: bytes | None = None) -> list[zenoh.Reply]:
    return list(session.get(selector, payload=payload, timeout=5.0))


def _get_ok(session: zenoh.Session, proc: subprocess.Popen, deadline_s: float = 90.0) -> Endpoints:
    """Ask until the service is ready (it replies with an error while it is still fitting)."""
    deadline = time.monotonic() + deadline_s
    last = "no reply"
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"service exited early with status {proc.returncode}"
        for reply in _get(session, KEYS.endpoints()):
            if reply.ok is not None:
                return decode(reply.ok.payload.to_bytes(), expected=Endpoints, source=KEYS.endpoints())
            last = reply.err.payload.to_string()
        time.sleep(0.3)
    pytest.fail(f"no Endpoints within {deadline_s} s (last: {last})")


def test_service_answers_get_and_survives_malformed_requests(
        client: zenoh.Session, start_service: Callable[[], subprocess.Popen]) -> None:
    published: list[bytes] = []
    metrics: list[bytes] = []
    # Callbacks stay trivial: append the bytes, decode later.
    sub_e = client.declare_subscriber(KEYS.endpoints(), lambda s: published.append(s.payload.to_bytes()))
    sub_m = client.declare_subscriber(KEYS.metrics("predictor", "0"), lambda s: metrics.append(s.payload.to_bytes()))
    service = start_service()  # after the subscribers, so they see the one publication

    msg = _get_ok(client, service)
    sets = np.array(msg.sets)
    assert sets.shape == (N, 3, 4)
    assert msg.report["n"] == N and "metrics" in msg.report and msg.report["generator"] == "drift"
    td = endpoints_to_tensordict(msg)
    from actors.room import Geometry, RoomConfig
    cfg = RoomConfig()
    cells = np.concatenate([td["start_cell"].numpy(), td["goal_cell"].numpy()], axis=-1)
    assert check(cells, Geometry(cfg).free, cfg.cell, cfg.start_band, cfg.goal_band) == []

    # Malformed requests: a payload, an unknown parameter, a bad count. Each gets an error reply.
    for selector, payload, words in ((KEYS.endpoints(), b"\x00garbage", "no payload"),
                                     (KEYS.endpoints() + "?colour=red", None, "unknown parameter"),
                                     (KEYS.endpoints() + "?sets=abc", None, "positive integer")):
        replies = _get(client, selector, payload)
        assert len(replies) == 1 and replies[0].err is not None, selector
        assert words in replies[0].err.payload.to_string()
        assert service.poll() is None

    # Still up and still answering, with a valid parameter too.
    replies = _get(client, KEYS.endpoints() + "?sets=2")
    assert replies and replies[0].ok is not None
    two = decode(replies[0].ok.payload.to_bytes(), expected=Endpoints)
    assert two.sets == msg.sets[:2]

    alive = [str(r.ok.key_expr) for r in client.liveliness().get(KEYS.alive_all(), timeout=2.0) if r.ok]
    assert KEYS.alive("predictor", "0") in alive

    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and not any(decode(m, expected=Metrics).values.get("ready") for m in metrics):
        time.sleep(0.1)
    last = decode(metrics[-1], expected=Metrics)
    assert last.role == "predictor" and last.values["ready"] is True and last.values["errors"] >= 3
    assert published and decode(published[0], expected=Endpoints).sets == msg.sets
    sub_e.undeclare()
    sub_m.undeclare()

    service.send_signal(signal.SIGTERM)
    assert service.wait(timeout=15) == 0
