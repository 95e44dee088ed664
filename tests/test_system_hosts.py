"""Two hosts: the router and the replay on one, an actor on the other, joined only by a network link.

The hosts are Linux network namespaces joined by a veth pair, made by the test itself (root
needed; skipped where `ip netns` is not allowed). The actor reaches the replay only through the
router's address on the link, which is how actors scale across machines.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from risnoma.bus.testing import stop_process

pytestmark = pytest.mark.timeout(300)

ROUTER_IP, ACTOR_IP = "10.231.0.1", "10.231.0.2"


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@pytest.fixture
def two_hosts():
    if shutil.which("ip") is None or os.geteuid() != 0:
        pytest.skip("needs root and iproute2 to make network namespaces")
    a, b = f"rn-a-{os.getpid()}", f"rn-b-{os.getpid()}"
    if _ip("netns", "add", a).returncode != 0:
        pytest.skip("this machine does not allow network namespaces")
    try:
        steps = [("netns", "add", b),
                 ("link", "add", f"va{os.getpid() % 10000}", "type", "veth", "peer", "name", f"vb{os.getpid() % 10000}"),
                 ("link", "set", f"va{os.getpid() % 10000}", "netns", a),
                 ("link", "set", f"vb{os.getpid() % 10000}", "netns", b),
                 ("-n", a, "addr", "add", f"{ROUTER_IP}/24", "dev", f"va{os.getpid() % 10000}"),
                 ("-n", b, "addr", "add", f"{ACTOR_IP}/24", "dev", f"vb{os.getpid() % 10000}"),
                 ("-n", a, "link", "set", f"va{os.getpid() % 10000}", "up"),
                 ("-n", b, "link", "set", f"vb{os.getpid() % 10000}", "up"),
                 ("-n", a, "link", "set", "lo", "up"),
                 ("-n", b, "link", "set", "lo", "up")]
        for step in steps:
            done = _ip(*step)
            assert done.returncode == 0, (step, done.stderr)
        yield a, b
    finally:
        _ip("netns", "del", a)
        _ip("netns", "del", b)


def _start(ns: str, *args: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "risnoma.deploy.cli", *args],
                            stdout=open(log, "wb"), stderr=subprocess.STDOUT)


def test_actor_on_another_host_fills_the_replay(two_hosts, tmp_path):
    host_a, host_b = two_hosts
    endpoint = f"tcp/{ROUTER_IP}:7447"
    common = ["--connect", endpoint, "--run", "hosts", "--no-shared-memory", "--connect-timeout-s", "60"]
    procs = []
    try:
        procs.append(_start(host_a, "router", "--listen", endpoint, log=tmp_path / "router.log"))
        procs.append(_start(host_a, "replay", *common, "--status-file", str(tmp_path / "replay.json"),
                            log=tmp_path / "replay.log"))
        deadline = time.monotonic() + 120
        while not (tmp_path / "replay.json").exists():
            assert time.monotonic() < deadline, (tmp_path / "replay.log").read_text()
            time.sleep(0.5)
        actor = _start(host_b, "actor", *common, "--envs", "4", "--batch", "32", "--max-steps", "40",
                       "--weights-timeout-s", "0", "--status-file", str(tmp_path / "actor.json"),
                       log=tmp_path / "actor.log")
        procs.append(actor)
        assert actor.wait(180) == 0, (tmp_path / "actor.log").read_text()
        sent = json.loads((tmp_path / "actor.json").read_text())["counters"]["sent_transitions"]
        assert sent == 160
        deadline = time.monotonic() + 30
        while True:
            replay = json.loads((tmp_path / "replay.json").read_text())["counters"]
            if replay["inserts"] >= sent or time.monotonic() > deadline:
                break
            time.sleep(0.3)
        assert replay["accepted_by_actor"] == {"0": sent}
        assert replay["rejected"] == 0
    finally:
        for p in reversed(procs):
            stop_process(p, timeout=30)
