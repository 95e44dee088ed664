"""The process tests' roles, forked from one warm fork server per pytest worker (`deploy.forkserver`,
what `risnoma up` starts its roles from) rather than each a fresh interpreter.

A fresh `python -m risnoma.deploy.cli actor ...` spends ~5 CPU-s importing torch, torchrl and the
role before it runs a line of its own (measured per command line over the whole suite, 2026-12-22:
4.4 s a replay, 6.4 s an actor, 9.4 s a learner); the process tests start ~35 of them, which on
two cores shared by two test workers was most of what they waited for. A forked role is the
process `up` runs: the same `main(argv)` with the environment given, its own process group, its
output in a log file, SIGTERM when the server goes (the server goes with the worker, even a killed
one). What differs from a fresh interpreter is what the server imported before the fork, which is
what every role of `up` shares too.
"""

from __future__ import annotations

import atexit
import os
import signal
import subprocess
from collections.abc import Sequence
from pathlib import Path

from risnoma.deploy.forkserver import ForkedProcess, ForkServer

# what the tests start: each role's module is imported once, in the server
MODULES = [
    "risnoma.actors.actor",
    "risnoma.replay.service",
    "risnoma.learner.service",
    "risnoma.learner.evaluate",
    "risnoma.predictor.service",
]

_server: ForkServer | None = None


def server() -> ForkServer:
    """This worker's fork server, started at its first use and closed when the worker exits."""
    global _server
    if _server is None:
        _server = ForkServer()
        _server.start(MODULES, title="risnoma fork-server (tests)")
        atexit.register(_server.close)
    return _server


def close() -> None:
    """Stop this worker's server (a test of `deploy.forkserver` starts its own: `multiprocessing` holds
    one per process); the next role starts a new one."""
    global _server
    if _server is not None:
        atexit.unregister(_server.close)
        _server.close()
        _server = None


class Role:
    """A forked `risnoma <command line>`: `subprocess.Popen`'s poll, wait, returncode, pid,
    send_signal, terminate and kill, and its output (stdout and stderr together, from its log)."""

    def __init__(self, command_line: Sequence[str], log: Path, env: dict[str, str] | None = None) -> None:
        self.log = Path(log)
        self.args = list(command_line)
        self._process: ForkedProcess = server().launch(self.args, self.log, dict(os.environ if env is None else env))
        self.pid = self._process.pid

    @property
    def returncode(self) -> int | None:
        return self._process.poll()

    def poll(self) -> int | None:
        return self._process.poll()

    def wait(self, timeout: float | None = None) -> int:
        return self._process.wait(timeout)

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def output(self) -> str:
        """What it wrote so far, stdout and stderr in the order written."""
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def communicate(self, timeout: float | None = None) -> tuple[str, None]:
        """Wait for it to end (`subprocess.TimeoutExpired` past `timeout`), then its output."""
        self.wait(timeout)
        return self.output(), None


def run(command_line: Sequence[str], log: Path, timeout: float) -> Role:
    """Start it and wait for its end (killed and `subprocess.TimeoutExpired` past `timeout`)."""
    role = Role(command_line, log)
    try:
        role.wait(timeout)
    except subprocess.TimeoutExpired:
        role.kill()
        role.wait(10)
        raise
    return role
