"""Roles forked from the fork server (`deploy.forkserver`) behave as the processes `up` started
before it: the command's exit status, output in the log, one SIGTERM stops them cleanly, the server
survives a stop signal meant for `up`, nothing outlives a SIGKILLed `up`; and what they import is
shared with the server, not copied."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import forked
import pytest

from risnoma.deploy.forkserver import ForkServer
from risnoma.deploy.supervisor import Child, Supervisor

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker


@pytest.fixture(autouse=True)
def _own_server() -> None:
    """These tests start their own fork server: `multiprocessing` keeps one per process, and the other
    process tests of this worker may have started theirs (tests/forked.py)."""
    forked.close()


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(condition, what: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _smaps_kb(pid: int, field: str) -> int:
    with open(f"/proc/{pid}/smaps_rollup") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise AssertionError(f"no {field} in /proc/{pid}/smaps_rollup")


@pytest.fixture(scope="module")
def server():
    forks = ForkServer()
    forks.start(["risnoma.actors.actor"], title="risnoma fork-server --run test")
    yield forks
    pid = forks.pid
    forks.close()
    assert not _alive(pid)


def _router(tmp_path: Path, forks: ForkServer | None, ident: str = "0", **child: object) -> Child:
    return Child(
        "router",
        ident,
        ["--listen", f"tcp/127.0.0.1:{_port()}"],
        tmp_path / "logs",
        threads=0,
        status=False,
        forks=forks,
        **child,
    )


def test_a_forked_command_exits_with_its_status_and_logs_its_output(tmp_path: Path, server: ForkServer) -> None:
    sup = Supervisor(tmp_path / "status")
    bad = sup.add(Child("train", "0", ["--no-such-flag"], tmp_path / "logs", status=False, restart=False, forks=server))
    good = sup.add(
        Child("version", "0", [], tmp_path / "logs", status=False, restart=False, command="--version", forks=server)
    )
    assert bad.proc.wait(60) == 2  # argparse's usage error, as `risnoma train --no-such-flag` exits
    assert "--no-such-flag" in bad.log_path.read_text()
    assert good.proc.wait(60) == 0
    assert "risnoma" in good.log_path.read_text().split("=== start", 1)[1]


def test_one_sigterm_stops_a_forked_role_cleanly(tmp_path: Path, server: ForkServer) -> None:
    sup = Supervisor(tmp_path / "status")
    router = sup.add(_router(tmp_path, server))
    _wait_for(lambda: "listening on" in router.log_path.read_text(), "the forked router did not start")
    assert os.getpgid(router.proc.pid) == router.proc.pid  # its own process group, as a Popen child
    # `ps` shows the role's command line, and the server's title
    assert b"risnoma.deploy.cli router --listen" in Path(f"/proc/{router.proc.pid}/cmdline").read_bytes()
    assert Path(f"/proc/{server.pid}/cmdline").read_bytes().startswith(b"risnoma fork-server --run test")
    sup.stop(["router"], timeout_s=30)
    assert router.stop_record == {"exit": 0, "clean": True, "why": "stopped cleanly"}
    assert sup.problems() == []


@pytest.mark.parametrize("forked", [True, False], ids=["forked", "own-interpreter"])
def test_a_role_runs_at_its_cpu_share(tmp_path: Path, server: ForkServer, forked: bool) -> None:
    """`up` starts actors niced and under SCHED_IDLE (the learner keeps its core): both ways of
    starting a role give it both; a role without them keeps the normal policy."""
    sup = Supervisor(tmp_path / "status")
    forks = server if forked else None
    idle = sup.add(_router(tmp_path, forks, nice=7, idle=True))
    plain = sup.add(_router(tmp_path, forks, "1"))
    for child in (idle, plain):
        _wait_for(lambda child=child: "listening on" in child.log_path.read_text(), f"{child.name} did not start")
    assert os.sched_getscheduler(idle.proc.pid) == os.SCHED_IDLE
    ours = os.getpriority(os.PRIO_PROCESS, 0)  # niceness adds to what the launcher has
    assert os.getpriority(os.PRIO_PROCESS, idle.proc.pid) == min(ours + 7, 19)
    assert os.sched_getscheduler(plain.proc.pid) == os.SCHED_OTHER
    assert os.getpriority(os.PRIO_PROCESS, plain.proc.pid) == ours
    sup.stop(["router"], timeout_s=30)
    assert sup.problems() == []


def test_the_server_outlives_a_sigterm_meant_for_up(tmp_path: Path, server: ForkServer) -> None:
    """A stop signal to `up`'s process group reaches the server too: it must not die of it (its
    death would SIGTERM every role at once, on top of the one `up` sends each)."""
    sup = Supervisor(tmp_path / "status")
    router = sup.add(_router(tmp_path, server))
    _wait_for(lambda: "listening on" in router.log_path.read_text(), "the forked router did not start")
    os.kill(server.pid, signal.SIGTERM)
    time.sleep(1.0)
    assert _alive(server.pid) and router.alive()
    sup.stop(["router"], timeout_s=30)
    assert router.stop_record["clean"], router.stop_record


def test_what_a_role_imported_is_shared_with_the_server(tmp_path: Path, server: ForkServer) -> None:
    """torch and the role's modules are in the server's memory; a forked role maps the same pages
    (shared, dirty: only a fork shares anonymous memory) instead of a copy of its own."""
    sup = Supervisor(tmp_path / "status")
    router = sup.add(_router(tmp_path, server))
    _wait_for(lambda: "listening on" in router.log_path.read_text(), "the forked router did not start")
    try:
        shared_mb = _smaps_kb(router.proc.pid, "Shared_Dirty") / 1024
        assert shared_mb > 150, f"only {shared_mb:.0f} MB shared with the fork server"
        assert "torch" in open(f"/proc/{router.proc.pid}/maps").read()
    finally:
        sup.stop(["router"], timeout_s=30)


LAUNCHER = textwrap.dedent("""
    import json, socket, sys
    from pathlib import Path
    from risnoma.deploy.forkserver import ForkServer
    from risnoma.deploy.supervisor import Child, Supervisor
    forks = ForkServer()
    forks.start([])
    logs = Path(sys.argv[1])
    sup = Supervisor(logs / "status")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0)); port = s.getsockname()[1]
    router = sup.add(Child("router", "0", ["--listen", f"tcp/127.0.0.1:{port}"], logs, threads=0, status=False,
                           forks=forks))
    print(json.dumps({"server": forks.pid, "router": router.proc.pid}), flush=True)
    import time
    time.sleep(600)
""")


def test_nothing_outlives_a_sigkilled_launcher(tmp_path: Path) -> None:
    launcher = subprocess.Popen([sys.executable, "-c", LAUNCHER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        pids = json.loads(launcher.stdout.readline())
        log = tmp_path / "router-0.log"
        _wait_for(lambda: log.exists() and "listening on" in log.read_text(), "the forked router did not start")
    finally:
        launcher.kill()
        launcher.wait()
    # the server's pipe from the launcher closes: it exits, and the router gets its parent-death SIGTERM
    _wait_for(
        lambda: not _alive(pids["server"]) and not _alive(pids["router"]),
        f"left behind: {[p for p in pids.values() if _alive(p)]}",
    )
    assert "SIGTERM received" in log.read_text()


def test_a_role_whose_server_died_counts_as_running_until_its_process_is_gone() -> None:
    """`multiprocessing` answers 255 for every role of a dead server at once, even one still
    stopping; `up` must not start a second copy beside it."""
    from types import SimpleNamespace

    from risnoma.deploy.forkserver import ForkedProcess

    role = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        forked = ForkedProcess(SimpleNamespace(pid=role.pid, exitcode=None, join=lambda timeout=None: None), ["x"])
        forked._process.exitcode = 255  # the server is gone
        assert forked.poll() is None and forked.returncode is None
        with pytest.raises(subprocess.TimeoutExpired):
            forked.wait(0.3)
    finally:
        role.kill()
        role.wait()
    assert forked.poll() == 255 and forked.wait(1) == 255


def test_a_dead_fork_server_fails_the_run_and_its_roles_restart_from_a_new_one(
    tmp_path: Path, server: ForkServer
) -> None:
    """Its roles stop on their parent-death SIGTERM: each counts as running until it is gone (no
    second copy started beside one still stopping), then as a crash (exit 255: its status died
    with the server) that is restarted, from a new server; the run names the server's death (the
    supervisor's poll does, so `up` and `risnoma actors` both say it)."""
    sup = Supervisor(tmp_path / "status")
    router = sup.add(_router(tmp_path, server))
    listening = lambda n: router.log_path.read_text().count("listening on") >= n  # noqa: E731
    _wait_for(lambda: listening(1), "the forked router did not start")
    old, pid = server.pid, router.proc.pid
    os.kill(old, signal.SIGKILL)
    _wait_for(lambda: not server.alive(), "the fork server did not die")
    sup.poll()
    sup.poll()  # once per death
    assert len(sup.failures) == 1 and f"fork server (pid {old}) died" in sup.failures[0]
    assert sup.events[0] == sup.failures[0]
    assert server.pid not in (None, old) and server.alive()
    _wait_for(lambda: router.proc.poll() is not None, "the router did not stop on its parent-death SIGTERM")
    assert not _alive(pid) and router.proc.returncode == 255
    assert "SIGTERM received" in router.log_path.read_text()
    _wait_for(lambda: (sup.poll(), router.restarts == 1)[1], "the router was not restarted")
    _wait_for(lambda: listening(2), "the router did not start again")
    sup.stop(["router"], timeout_s=30)
    assert router.stop_record["clean"], router.stop_record
    problems = sup.problems()
    assert problems[0] == sup.failures[0]
    assert any(p.startswith("router-0 crashed (exited with 255") for p in problems), problems
