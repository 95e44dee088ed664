"""Roles forked from one warm process: torch and the roles' modules load once per host, not once per role.

`import torch` (this CUDA build) costs every process ~280 MB of private memory and 3-5 s of CPU
before any role code runs; tensordict, torchrl and the roles' modules add ~200 MB and ~2 s more.
`risnoma up` therefore starts, next to the router, one fork server (`multiprocessing`'s
"forkserver" context) that imports them all once (`risnoma.deploy.preload`); replay, learner,
actors and the predictor are forked from it. Their imported pages stay shared copy-on-write, so
a role costs the host its own work plus a share of one torch, and skips the imports at start:
`up` is running in ~11 s instead of ~17 (both measured by `bench/role_memory.py`).

A forked role is what `python -m risnoma.deploy.cli <command> ...` would be: the same `main(argv)`,
its output in its log file, its own process group, SIGTERM when its parent (the server) dies, the
environment `up` gives it. The server dies with `up` (even a SIGKILLed one: its pipe from `up`
closes), and with it every forked role (parent-death signal). `--no-fork` starts each role as
its own interpreter instead.
"""

from __future__ import annotations

import io
import multiprocessing
import multiprocessing.forkserver
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import setproctitle

PRELOAD = "risnoma.deploy.preload"
# The fork server's libraries start their thread pools at import: one thread each, as in every role
# (a fork keeps only the forking thread; and each role limits its own pools again in setup_process).
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
TITLE = "RISNOMA_FORK_SERVER_TITLE"  # the server's command line in `ps` (PRELOAD sets it)
KEEP_SIGTERM = "RISNOMA_FORK_SERVER_KEEP_SIGTERM"  # "1": PRELOAD leaves SIGTERM at its default


def _run_role(command_line: list[str], log_path: str, env: dict[str, str], nice: int, idle: bool) -> None:
    """In the forked child: become a role process like a fresh one, then run the command."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the server ignores it (preload); a role starts with the default
    # The server passes every child the write end of `up`'s "alive" pipe; a child that kept it would
    # keep the server alive after `up` died, and so itself (no parent-death signal): close it.
    # multiprocessing has no public way; typeshed does not declare its private state, hence Any
    server: Any = multiprocessing.forkserver._forkserver
    if server._forkserver_alive_fd is not None:  # noqa: SLF001
        os.close(server._forkserver_alive_fd)
        server._forkserver_alive_fd = None
    from risnoma.deploy.supervisor import child_setup

    child_setup(nice, idle)()  # parent-death SIGTERM, its own process group, CPU share: as a Popen child
    fd = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    for stream in (sys.stdout, sys.stderr):
        if isinstance(stream, io.TextIOWrapper):
            stream.reconfigure(line_buffering=True)
    os.environ.clear()
    os.environ.update(env)
    sys.argv = [sys.executable, *command_line]
    # `ps` and /proc/PID/cmdline show the role's command, not the server's
    setproctitle.setproctitle(" ".join([sys.executable, "-m", "risnoma.deploy.cli", *command_line]))
    from risnoma.deploy.cli import main

    sys.exit(main(command_line))


def _start_time(pid: int) -> str | None:
    """The process's start time (clock ticks after boot), None when no live process has this pid:
    with the pid, what names one process whatever pid is reused later."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return None if fields[0] == "Z" else fields[19]


class ForkedProcess:
    """A forked role as `Supervisor` sees a child: `subprocess.Popen`'s poll/wait/returncode/pid,
    and `signal_group` (the role leads its own process group).

    Its exit status comes from the server (the role is the server's child, not ours). A server
    that died leaves `multiprocessing` with 255 for every role it forked, even one still stopping
    on its parent-death SIGTERM: such a role counts as running until its process is gone."""

    def __init__(self, process: multiprocessing.process.BaseProcess, command_line: list[str]) -> None:
        self._process = process
        if process.pid is None:
            raise ValueError("a ForkedProcess is made of a started process")
        self.pid: int = process.pid
        self.args = command_line
        self._started = _start_time(self.pid)

    @property
    def returncode(self) -> int | None:
        return self.poll()

    def poll(self) -> int | None:
        code = self._process.exitcode
        if code is not None and self._started is not None and _start_time(self.pid) == self._started:
            return None  # the server is gone, the role is not (yet)
        return code

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        self._process.join(timeout)
        while (code := self.poll()) is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            time.sleep(0.05)
        return code

    def signal_group(self, sig: int) -> None:
        try:
            os.killpg(self.pid, sig)
        except ProcessLookupError:  # not yet its own group leader (just forked): the process alone
            if self.poll() is None:
                try:
                    os.kill(self.pid, sig)
                except ProcessLookupError:
                    pass


class ForkServer:
    """One host's fork server: `start()` at once (its imports run while the router starts), then
    `launch()` each role; `pid` for its memory."""

    def __init__(self, ignore_sigterm: bool = True) -> None:
        """`ignore_sigterm`: the server (and what it forks, until it sets its own) ignores SIGTERM, as
        `up`'s must (a stop signal to `up`'s group is `up`'s to hand on); a pool's server (`risnoma
        reproduce`) keeps the default, so that `Pool.terminate` stops a worker at any moment."""
        self._context = multiprocessing.get_context("forkserver")
        self._title = "risnoma fork-server"
        self._ignore_sigterm = ignore_sigterm

    def start(self, modules: list[str], title: str = "risnoma fork-server") -> None:
        """Spawn the server; it imports `modules` (the roles' own) and `PRELOAD` in the background
        (the first `launch` waits for them). `title`: its command line in `ps`."""
        self._context.set_forkserver_preload([*modules, PRELOAD])
        self._title = title
        self._ensure_running()

    def restart(self) -> None:
        """A new server where this one died (its imports run in the background, as at `start`)."""
        self._ensure_running()

    def _ensure_running(self) -> None:
        """Start the server, or a new one where it died (`multiprocessing` would start one itself,
        without this environment)."""
        server_env = {**ONE_THREAD, TITLE: self._title, KEEP_SIGTERM: "0" if self._ignore_sigterm else "1"}
        saved = {k: os.environ.get(k) for k in server_env}
        os.environ.update(server_env)
        try:
            multiprocessing.forkserver.ensure_running()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    @property
    def pid(self) -> int | None:
        server: Any = multiprocessing.forkserver._forkserver  # private state typeshed does not declare
        return server._forkserver_pid  # noqa: SLF001

    def alive(self) -> bool:
        """Whether the server still runs (when it dies, every role forked from it gets SIGTERM)."""
        pid = self.pid  # /proc, not waitpid: reaping it here would break multiprocessing's check before a fork
        return pid is not None and _start_time(pid) is not None

    def launch(
        self, command_line: list[str], log_path: Path, env: dict[str, str], nice: int = 0, idle: bool = False
    ) -> ForkedProcess:
        """Fork `risnoma <command_line>` with its output appended to `log_path`."""
        self._ensure_running()
        process = self._context.Process(
            target=_run_role,
            args=(command_line, str(log_path), env, nice, idle),
            name=" ".join(command_line[:1]),
            daemon=True,
        )
        process.start()
        return ForkedProcess(process, command_line)

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the server once the roles forked from it have stopped: close its pipe from here (it
        exits at the pipe's end), wait up to `timeout_s`, then kill it."""
        # its own `_stop` waits without a limit; typeshed does not declare its private state
        server: Any = multiprocessing.forkserver._forkserver  # noqa: SLF001
        pid = server._forkserver_pid
        if pid is None:
            return
        os.close(server._forkserver_alive_fd)
        server._forkserver_alive_fd = server._forkserver_pid = None
        deadline = time.monotonic() + timeout_s
        while os.waitpid(pid, os.WNOHANG) == (0, 0):
            if time.monotonic() > deadline:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                break
            time.sleep(0.05)
