"""`risnoma up --ray`: the roles placed by Ray on a two-node cluster, the second node in a network
namespace joined by a veth pair (as the two-host test does). Actors land on the second node, replay
and learner on the first; every transition sent arrives, the learner trains, every actor follows
its weights, and nothing (Ray included) is left running. `--ray auto` with no cluster starts a
local one on loopback. Skipped where Ray is not installed or namespaces are not allowed."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from up_harness import processes_with

from risnoma.bus.testing import free_port, small_system_config
from risnoma.deploy.up_config import up_command

pytest.importorskip("ray", reason="Ray is not installed (pip install 'risnoma[ray]')")
pytestmark = [pytest.mark.timeout(900), pytest.mark.xdist_group("system")]

HEAD_IP, NODE_IP = "10.232.0.1", "10.232.0.2"
CONFIG = small_system_config(connect_timeout_s=120.0, shared_memory=False)


@pytest.fixture(autouse=True)
def _without_the_coverage_import_hook(monkeypatch):
    """The Ray cluster and `up --ray` run without tests/coverage_site (coverage still measures them):
    with it, in both whole-suite runs on a loaded machine (2026-12-23), an actor Ray placed missed
    its 25 s stop deadline at exit (no Python frame left: the interpreter's finalization; the cause
    was not found), while the suite without the hook passed under the same load and this test alone
    with it passed on a lighter one. Ray's processes run as they did before the hook."""
    kept = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p and Path(p).name != "coverage_site"]
    if kept:
        monkeypatch.setenv("PYTHONPATH", os.pathsep.join(kept))
    else:
        monkeypatch.delenv("PYTHONPATH", raising=False)


def _run(*cmd: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        list(cmd), capture_output=True, text=True, timeout=timeout, env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    )


def _ray_processes() -> list[int]:
    return sorted(set(processes_with("raylet") + processes_with("gcs_server")))


@pytest.fixture
def two_node_cluster(tmp_path, monkeypatch):
    if shutil.which("ip") is None or os.geteuid() != 0:
        pytest.skip("needs root and iproute2 to make a network namespace")
    if _ray_processes():
        pytest.skip("a Ray cluster is already running on this machine (the test stops every Ray process it finds)")
    # Token authentication, as Ray (2.61 as installed from PyPI on 2026-12-16) starts clusters by
    # default: one token for both nodes and for `up`'s Ray client, in a file of this test's own
    # (not ~/.ray/auth_token), handed to every process through the environment.
    token = tmp_path / "ray_auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    monkeypatch.setenv("RAY_AUTH_MODE", "token")
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(token))
    tag = os.getpid() % 10000
    ns, host_end, ns_end = f"rr-{tag}", f"rh{tag}", f"rn{tag}"
    if _run("ip", "netns", "add", ns).returncode != 0:
        pytest.skip("this machine does not allow network namespaces")
    ray_bin = str(Path(sys.executable).with_name("ray"))
    port = free_port()
    temp = f"/tmp/rt{tag}"
    try:
        for step in (
            ("link", "add", host_end, "type", "veth", "peer", "name", ns_end),
            ("link", "set", ns_end, "netns", ns),
            ("addr", "add", f"{HEAD_IP}/24", "dev", host_end),
            ("link", "set", host_end, "up"),
            ("-n", ns, "addr", "add", f"{NODE_IP}/24", "dev", ns_end),
            ("-n", ns, "link", "set", ns_end, "up"),
            ("-n", ns, "link", "set", "lo", "up"),
        ):
            done = _run("ip", *step)
            assert done.returncode == 0, (step, done.stderr)
        head = _run(
            ray_bin,
            "start",
            "--head",
            "--node-ip-address",
            HEAD_IP,
            "--port",
            str(port),
            "--num-cpus",
            "2",
            "--include-dashboard=false",
            "--disable-usage-stats",
            "--temp-dir",
            temp,
            timeout=180,
        )
        assert head.returncode == 0, head.stdout[-2000:] + head.stderr[-2000:]
        node = _run(
            "ip",
            "netns",
            "exec",
            ns,
            ray_bin,
            "start",
            "--address",
            f"{HEAD_IP}:{port}",
            "--node-ip-address",
            NODE_IP,
            "--num-cpus",
            "2",
            "--resources",
            '{"actor_host": 4}',
            "--disable-usage-stats",
            timeout=180,
        )
        assert node.returncode == 0, node.stdout[-2000:] + node.stderr[-2000:]
        deadline = time.monotonic() + 120
        while "actor_host" not in _run(ray_bin, "status", "--address", f"{HEAD_IP}:{port}").stdout:
            assert time.monotonic() < deadline, "the second node did not join the cluster"
            time.sleep(2)
        yield f"{HEAD_IP}:{port}"
    finally:
        _run("ip", "netns", "exec", ns, ray_bin, "stop", "--force", timeout=120)
        _run(ray_bin, "stop", "--force", timeout=120)
        _run("ip", "netns", "del", ns)
        _run("ip", "link", "del", host_end)
        shutil.rmtree(temp, ignore_errors=True)
        deadline = time.monotonic() + 30
        while _ray_processes() and time.monotonic() < deadline:
            time.sleep(1)
        left = _ray_processes()
        for pid in left:  # `ray stop` missed them (a run interrupted while the cluster started): none may stay
            os.kill(pid, signal.SIGKILL)
        assert not left, "Ray processes left running"


def test_up_places_actors_on_the_second_node_and_leaves_nothing_running(two_node_cluster, tmp_path):
    run = f"ray{os.getpid()}"
    config = tmp_path / "system.toml"
    config.write_text(CONFIG)
    out = tmp_path / run
    cmd = up_command(
        config,
        run,
        out,
        "--ray",
        two_node_cluster,
        "--ray-actor-resource",
        "actor_host",
        "--router-host",
        HEAD_IP,
        "--actors",
        "2",
        "--updates",
        "300",  # past the replay's error buffer: the actors pace the learner, so each acts with several versions
        "--no-predictor",
        "--no-view",
        port=free_port(),
    )
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=800)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ok"], summary["problems"]
    assert summary["placement"] == {
        "router-0": "local",
        "replay-0": HEAD_IP,
        "learner-0": HEAD_IP,
        "actor-0": NODE_IP,
        "actor-1": NODE_IP,
    }
    for ident, a in summary["actors"].items():
        assert a["sent"] == a["received"] > 0, (ident, a)
        assert len(a["weights_versions"]) >= 2, (ident, a["weights_versions"])  # it followed the learner
    assert summary["transitions"]["adds_up"]
    assert summary["learner"]["updates"] >= 300
    # Logs and status files came back into the run folder from the node the role ran on.
    assert "acting with weights version" in (out / "logs" / "actor-1.log").read_text()
    assert (out / "status" / "actor-1.1.json").exists()
    left = processes_with(run)
    assert not left, "role processes left running"
    record = json.loads((out / "run.json").read_text())
    assert sorted(record["ray"]["nodes"]) == [HEAD_IP, NODE_IP]


def test_ray_auto_without_a_cluster_starts_one_on_loopback(tmp_path):
    """`up --ray auto` with no cluster running starts a local one bound to 127.0.0.1 (not the
    machine's network address), and `up`'s node, where the router goes, is that address."""
    if _ray_processes():
        pytest.skip("a Ray cluster is already running on this machine")
    probe = (
        "import json, ray\n"
        "from risnoma.deploy.ray_placement import RayLauncher\n"
        "launcher = RayLauncher('auto', 'loopback')\n"
        "print(json.dumps({'home': launcher.node_ip, 'nodes': [n['NodeManagerAddress'] for n in ray.nodes()]}))\n"
        "ray.shutdown()\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    try:
        done = subprocess.run(
            [sys.executable, "-c", probe],
            capture_output=True,
            text=True,
            timeout=240,
            cwd=tmp_path,
            env={**env, "RAY_USAGE_STATS_ENABLED": "0"},
        )
        assert done.returncode == 0, done.stderr[-3000:]
        seen = json.loads(done.stdout.strip().splitlines()[-1])
        assert seen == {"home": "127.0.0.1", "nodes": ["127.0.0.1"]}, seen
    finally:
        deadline = time.monotonic() + 30
        while _ray_processes() and time.monotonic() < deadline:
            time.sleep(1)
        for pid in _ray_processes():
            os.kill(pid, signal.SIGKILL)
    assert not _ray_processes(), "Ray processes left running"
