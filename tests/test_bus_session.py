"""Sessions: a router-mode session and two clients on localhost exchange every message type."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator

import pytest
import zenoh

from risnoma.bus.net.keys import Keys, qos
from risnoma.bus.net.session import (
    BusConfig,
    BusConnectError,
    BusSecurity,
    declare_alive,
    make_zenoh_config,
    open_session,
    sample_times,
)
from risnoma.bus.testing import free_port, messages_equal, sample_messages
from risnoma.bus.wire.codec import decode, encode
from risnoma.bus.wire.messages import (
    Ack,
    Demand,
    Endpoints,
    Metrics,
    PriorityUpdate,
    SampleBatch,
    TransitionBatch,
    Weights,
)

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker

KEYS = Keys("t")
KEY_OF = {
    TransitionBatch: ("transitions", KEYS.transitions("a0")),
    SampleBatch: ("batches", KEYS.batches("l0")),
    PriorityUpdate: ("priorities", KEYS.priorities()),
    Weights: ("weights", KEYS.weights()),
    Demand: ("demand", KEYS.demand("l0")),
    Endpoints: ("endpoints", KEYS.endpoints()),
    Metrics: ("metrics", KEYS.metrics("actor", "0")),
    Ack: ("acks", KEYS.acks()),
}


@pytest.fixture
def bus() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    port = free_port()
    router = open_session(BusConfig(mode="router", connect=[], listen=[f"tcp/127.0.0.1:{port}"]))
    cfg = BusConfig(connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_s=5.0, run="t")
    a, b = open_session(cfg), open_session(cfg)
    yield a, b
    for s in (a, b, router):
        s.close()


def _wait(pred: object, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():  # type: ignore[operator]
            return True
        time.sleep(0.01)
    return False


def test_clients_exchange_every_message_type(bus: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = bus
    sub = b.declare_subscriber(KEYS.everything())
    messages = sample_messages()
    pubs = {type(m): a.declare_publisher(KEY_OF[type(m)][1], **qos(KEY_OF[type(m)][0])) for m in messages}
    assert _wait(lambda: all(p.matching_status.matching for p in pubs.values())), "subscriber never matched"
    for m in messages:
        pubs[type(m)].put(encode(m))
    got = []
    assert _wait(lambda: got.append(s) if (s := sub.try_recv()) is not None else len(got) >= len(messages))
    assert len(got) == len(messages)
    for sample, sent in zip(got, messages, strict=True):
        assert str(sample.key_expr) == KEY_OF[type(sent)][1]
        msg = decode(sample.payload.to_bytes(), expected=type(sent), source=str(sample.key_expr))
        assert messages_equal(msg, sent)
        published = sample_times(sample)
        assert published is not None and abs(published / 1e9 - time.time()) < 60
    sub.undeclare()


def test_put_with_session_qos(bus: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = bus
    sub = b.declare_subscriber(KEYS.demand_all())
    time.sleep(0.2)  # session.put has no matching status to wait on
    a.put(KEYS.demand("l9"), encode(Demand("l9", 2)), **qos("demand", for_put=True))
    sample = sub.recv()
    assert decode(sample.payload.to_bytes(), Demand) == Demand("l9", 2)
    sub.undeclare()


def test_liveliness_tokens(bus: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = bus
    token = declare_alive(a, KEYS, "actor", "3")
    replies: list[str] = []

    def alive() -> bool:
        replies[:] = [str(r.ok.key_expr) for r in b.liveliness().get(KEYS.alive_all(), timeout=1.0) if r.ok]
        return bool(replies)

    assert _wait(alive)
    assert replies == [KEYS.alive("actor", "3")]
    token.undeclare()


def test_dead_endpoint_raises_clear_error() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(BusConnectError, match=f"could not reach a zenoh router or peer at {endpoint} within 0.5 s"):
        open_session(BusConfig(connect=[endpoint], connect_timeout_s=0.5))


def test_dead_endpoint_cli_exits_with_message(tmp_path: object) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "risnoma.deploy.cli",
            "record",
            "--connect",
            endpoint,
            "--connect-timeout-s",
            "0.5",
            "--out",
            f"{tmp_path}/x.mcap",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1
    assert f"could not reach a zenoh router or peer at {endpoint}" in proc.stderr
    assert "recorder/default" in proc.stderr


def test_config_options(tmp_path) -> None:
    for name in ("ca.pem", "c.pem", "k.pem", "pw"):
        (tmp_path / name).write_text("-")
    sec = BusSecurity(
        user="u",
        password_file=str(tmp_path / "pw"),
        root_ca=str(tmp_path / "ca.pem"),
        cert=str(tmp_path / "c.pem"),
        key=str(tmp_path / "k.pem"),
    )
    conf = make_zenoh_config(BusConfig(mode="peer", listen=["tcp/127.0.0.1:0"], shared_memory=False, security=sec))
    assert '"peer"' in conf.get_json("mode")
    assert "false" in conf.get_json("transport/shared_memory/enabled")
    assert '"u"' in conf.get_json("transport/auth/usrpwd/user")
    assert "c.pem" in conf.get_json("transport/link/tls/connect_certificate")
    assert "false" in conf.get_json("scouting/multicast/enabled")
    with pytest.raises(ValueError, match="both a user and a password"):
        make_zenoh_config(BusConfig(security=BusSecurity(user="u")))
    with pytest.raises(ValueError, match="bad zenoh mode"):
        make_zenoh_config(BusConfig(mode="hub"))  # type: ignore[arg-type]


def test_setup_process_signals_and_log_format() -> None:
    code = (
        "import sys; from bus.role.process import setup_process; import logging, torch\n"
        "stop = setup_process('actor', '7', threads=1)\n"
        "logging.getLogger('x').info('ready threads=%d', torch.get_num_threads()); sys.stderr.flush()\n"
        "print('stopped' if stop.wait(30) else 'timeout', flush=True)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()  # type: ignore[union-attr]
        assert "actor/7 INFO x: ready threads=1" in line
        proc.terminate()
        out, err = proc.communicate(timeout=30)
        assert out.strip() == "stopped" and "SIGTERM received" in err
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_stop_deadline_dumps_stacks_and_exits() -> None:
    """A service stuck after SIGTERM does not hang on: past its deadline it shows where it is and exits."""
    code = (
        "import sys, time; from bus.role.process import setup_process\n"
        "stop = setup_process('replay', '0', threads=0, stop_deadline_s=1.0)\n"
        "print('ready', flush=True)\n"
        "stop.wait(30)\n"
        "def stuck_in_teardown():\n"
        "    time.sleep(60)\n"
        "stuck_in_teardown()\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"  # type: ignore[union-attr]
        proc.terminate()
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 1
        assert "SIGTERM received" in err and "stuck_in_teardown" in err  # the stack says where it hung
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
