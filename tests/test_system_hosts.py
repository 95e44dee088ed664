"""Two hosts: the router and the replay on one, an actor on the other, joined only by a network link.

The hosts are Linux network namespaces joined by a veth pair, made by the test itself (root
needed; skipped where `ip netns` is not allowed). The actor reaches the replay only through the
router's address on the link, which is how actors scale across machines.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from risnoma.bus.testing import stop_process

pytestmark = [
    pytest.mark.timeout(300),
    pytest.mark.xdist_group("processes"),
]  # beside the roles: the two groups balance (pyproject.toml)

ROUTER_IP, ACTOR_IP = "10.231.0.1", "10.231.0.2"


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


def _veth(ns: str) -> str:
    """The name of the link end inside host `ns` (made by `two_hosts`)."""
    return f"{'va' if '-a-' in ns else 'vb'}{os.getpid() % 10000}"


@pytest.fixture
def two_hosts():
    if shutil.which("ip") is None or os.geteuid() != 0:
        pytest.skip("needs root and iproute2 to make network namespaces")
    a, b = f"rn-a-{os.getpid()}", f"rn-b-{os.getpid()}"
    if _ip("netns", "add", a).returncode != 0:
        pytest.skip("this machine does not allow network namespaces")
    try:
        steps = [
            ("netns", "add", b),
            ("link", "add", f"va{os.getpid() % 10000}", "type", "veth", "peer", "name", f"vb{os.getpid() % 10000}"),
            ("link", "set", f"va{os.getpid() % 10000}", "netns", a),
            ("link", "set", f"vb{os.getpid() % 10000}", "netns", b),
            ("-n", a, "addr", "add", f"{ROUTER_IP}/24", "dev", f"va{os.getpid() % 10000}"),
            ("-n", b, "addr", "add", f"{ACTOR_IP}/24", "dev", f"vb{os.getpid() % 10000}"),
            ("-n", a, "link", "set", f"va{os.getpid() % 10000}", "up"),
            ("-n", b, "link", "set", f"vb{os.getpid() % 10000}", "up"),
            ("-n", a, "link", "set", "lo", "up"),
            ("-n", b, "link", "set", "lo", "up"),
        ]
        for step in steps:
            done = _ip(*step)
            assert done.returncode == 0, (step, done.stderr)
        yield a, b
    finally:
        _ip("netns", "del", a)
        _ip("netns", "del", b)


def _start(ns: str, *args: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, sys.executable, "-m", "risnoma.deploy.cli", *args],
        stdout=open(log, "wb"),
        stderr=subprocess.STDOUT,
    )


ENDPOINT = f"tcp/{ROUTER_IP}:7447"
COMMON = ["--connect", ENDPOINT, "--run", "hosts", "--no-shared-memory", "--connect-timeout-s", "60"]
ACTOR_BUDGET = ["--envs", "4", "--batch", "32", "--max-steps", "40"]  # 160 transitions
SMALL_ACTOR = [*ACTOR_BUDGET, "--weights-timeout-s", "0"]  # acts at once, with its own initial weights


def _router_and_replay(host: str, tmp_path: Path, procs: list) -> None:
    procs.append(_start(host, "router", "--listen", ENDPOINT, log=tmp_path / "router.log"))
    procs.append(
        _start(host, "replay", *COMMON, "--status-file", str(tmp_path / "replay.json"), log=tmp_path / "replay.log")
    )
    deadline = time.monotonic() + 120
    while not (tmp_path / "replay.json").exists():
        assert time.monotonic() < deadline, (tmp_path / "replay.log").read_text()
        time.sleep(0.5)


def _replay_once_it_has(tmp_path: Path, transitions: int) -> dict:
    deadline = time.monotonic() + 30
    while True:
        replay = json.loads((tmp_path / "replay.json").read_text())["counters"]
        if replay["inserts"] >= transitions or time.monotonic() > deadline:
            return replay
        time.sleep(0.3)


def test_an_actor_host_runs_an_actor_and_a_forked_pair_and_each_fills_the_replay(two_hosts, tmp_path):
    """On the actor host at once: `risnoma actor` (its own interpreter) and `risnoma actors --count 2`
    (both forked from one fork server there). Each of the three takes a free id of its own through
    the router, every transition reaches the replay on the other host, each stops cleanly, the
    pair's memory is reported. The lone actor holds its id while it waits for weights (there is no
    learner), so the three are alive together whatever the pair's start-up takes: a lone actor that
    had finished before the pair claimed would leave its id free for one of them (a CI run saw that)."""
    host_a, host_b = two_hosts
    procs = []
    try:
        _router_and_replay(host_a, tmp_path, procs)
        waiting = [*ACTOR_BUDGET, "--weights-timeout-s", "600"]  # no learner: it waits, holding its id
        actor = _start(
            host_b,
            "actor",
            *COMMON,
            *waiting,
            "--status-file",
            str(tmp_path / "actor.json"),
            log=tmp_path / "actor.log",
        )
        procs.append(actor)
        _wait(lambda: b"actor 0: " in (tmp_path / "actor.log").read_bytes(), 120, "id claimed by the lone actor")
        actors = _start(
            host_b,
            "actors",
            "--count",
            "2",
            "--logs",
            str(tmp_path / "actors"),
            *COMMON,
            *SMALL_ACTOR,
            log=tmp_path / "actors.log",
        )
        procs.append(actors)
        assert actors.wait(240) == 0, (tmp_path / "actors.log").read_text()
        assert actor.poll() is None, (tmp_path / "actor.log").read_text()  # still waiting for weights
        actor.send_signal(signal.SIGINT)
        assert actor.wait(60) == 0, (tmp_path / "actor.log").read_text()
        lone = json.loads((tmp_path / "actor.json").read_text())
        assert lone["counters"]["sent_transitions"] == 0 and lone["id"] == "0", lone
        summary = json.loads((tmp_path / "actors" / "summary.json").read_text())
        assert summary["ok"] and summary["problems"] == [], summary
        pair = [i for row in summary["actors"] for i in row["ids"]]
        assert sorted([*pair, lone["id"]]) == ["0", "1", "2"], (pair, lone["id"])  # a free id each, whoever won which
        assert [row["sent"] for row in summary["actors"]] == [160, 160]
        assert all(row["stop"]["clean"] for row in summary["actors"]), summary["actors"]
        assert {"actor-0", "actor-1", "fork-server"} <= set(summary["pss_mb"]), summary["pss_mb"]
        replay = _replay_once_it_has(tmp_path, 320)
        assert replay["accepted_by_actor"] == {"1": 160, "2": 160}
        assert replay["rejected"] == 0
    finally:
        for p in reversed(procs):
            stop_process(p, timeout=30)


def _counters(path: Path) -> dict:
    return json.loads(path.read_text())["counters"] if path.exists() else {}


def _wait(cond, timeout: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"no {what} within {timeout:.0f} s"
        time.sleep(0.3)


PARTITION_S = 15.0  # beyond Zenoh's 10 s lease: the session to the router expires and comes back


def test_an_actor_host_cut_off_for_15_s_waits_and_loses_nothing(two_hosts, tmp_path):
    """The actor host's link down for 15 s mid-run, then up again: the actor's outbox fills and it
    waits (counted, with the seconds), its Zenoh session comes back by itself, it re-sends what
    was never acknowledged, and at its clean stop every batch it sent is acknowledged and stored
    exactly once (duplicates dropped by the replay, never stored twice)."""
    host_a, host_b = two_hosts
    procs = []
    actor_status, replay_status = tmp_path / "actor.json", tmp_path / "replay.json"
    try:
        _router_and_replay(host_a, tmp_path, procs)
        actor = _start(
            host_b,
            "actor",
            *COMMON,
            "--envs",
            "4",
            "--batch",
            "32",
            "--outbox-batches",
            "4",
            "--weights-timeout-s",
            "0",
            "--status-file",
            str(actor_status),
            log=tmp_path / "actor.log",
        )
        procs.append(actor)
        _wait(lambda: _counters(replay_status).get("inserts", 0) >= 320, 120, "transitions before the cut")
        assert _ip("-n", host_b, "link", "set", _veth(host_b), "down").returncode == 0
        time.sleep(PARTITION_S)
        during = _counters(actor_status)
        assert _ip("-n", host_b, "link", "set", _veth(host_b), "up").returncode == 0
        assert actor.poll() is None, (tmp_path / "actor.log").read_text()[-3000:]
        assert during["outbox_waits"] >= 1, during  # its outbox full of unacknowledged batches, it waited
        assert during["outbox_wait_s"] >= PARTITION_S / 2, during  # and the status file says for how long
        stored_during = _counters(replay_status)["inserts"]
        _wait(
            lambda: _counters(replay_status)["inserts"] >= stored_during + 640,
            120,
            "transitions after the link returned",
        )
        actor.send_signal(2)  # SIGINT: a clean stop, which waits for the last acknowledgements
        assert actor.wait(60) == 0, (tmp_path / "actor.log").read_text()[-3000:]
        sent = _counters(actor_status)
        replay = _replay_once_it_has(tmp_path, sent["sent_transitions"])
        assert sent["acked_transitions"] == sent["sent_transitions"], sent
        assert replay["accepted_by_actor"] == {"0": sent["sent_transitions"]}, (replay, sent)
        assert replay["rejected"] == 0
        assert sent["outbox_wait_s"] >= during["outbox_wait_s"], sent  # the stall, in seconds
    finally:
        for p in reversed(procs):
            stop_process(p, timeout=30)
