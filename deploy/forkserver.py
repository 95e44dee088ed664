"""Roles forked from one warm process: torch and the roles' modules load once per host, not once per role.

`import torch` (this CUDA build) costs every process ~280 MB of private memory and 3-5 s of CPU
before any role code runs; tensordict, torchrl and the roles' modules add ~200 MB and ~2 s more.
`risnoma up` therefore starts, next to the router, one fork server (`multiprocessing`'s
"forkserver" context) that imports them all once (`risnoma.deploy.preload`); replay, learner,
actors and the predictor are forked from it. Their imported pages stay shared copy-on-write, so
a role costs the host its own work plus a share of one torch, and starts in ~0.1 s instead of
~5 s (both measured in `bench/README.md`).

A forked role is what `python -m risnoma.deploy.cli <command> ...` would be: the same `main(argv)`,
its output in its log file, its own process group, SIGTERM when its parent (the server) dies, the
environment `up` gives it. The server dies with `up` (even a SIGKILLed one: its pipe from `up`
closes), and with it every forked role (parent-death signal). `--no-fork` starts each role as
its own interpreter instead.
"""
from __future__ import annotations

import ctypes
import multiprocessing
import multiprocessing.forkserver
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import setproctitle

PRELOAD = "risnoma.deploy.preload"
# The fork server's libraries start their thread pools at import: one thread each, as in every role
# (a fork keeps only the forking thread; and each role limits its own pools again in setup_process).
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
TITLE = "RISNOMA_FORK_SERVER_TITLE"  # the server's command line in `ps` (PRELOAD sets it)


def _run_role(command_line: list[str], log_path: str, env: dict[str, str], nice: int) -> None:
    """In the forked child: become a role process like a fresh one, then run the command."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the server ignores it (preload); a role starts with the default
    # The server passes every child the write end of `up`'s "alive" pipe; a child that kept it would
    # keep the server alive after `up` died, and so itself (no parent-death signal): close it.
    server = multiprocessing.forkserver._forkserver
    if server._forkserver_alive_fd is not None:  # noqa: SLF001 (multiprocessing has no public way)
        os.close(server._forkserver_alive_fd)
        server._forkserver_alive_fd = None
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass
    os.setpgrp()
    if nice:
        os.nice(nice)
    fd = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stdout.reconfigure(line_buffering=True)
    sys.stderr.reconfigure(line_buffering=True)
    os.environ.clear()
    os.environ.update(env)
    sys.argv = [sys.executable, *command_line]
    # `ps` and /proc/PID/cmdline show the role's command, not the server's
    setproctitle.setproctitle(" ".join([sys.executable, "-m", "risnoma.deploy.cli", *command_line]))
    from risnoma.deploy.cli import main

    sys.exit(main(command_line))


class ForkedProcess:
    """A forked role as `Supervisor` sees a child: `subprocess.Popen`'s poll/wait/returncode/pid,
    and `signal_group` (the role leads its own process group)."""

    def __init__(self, process: multiprocessing.process.BaseProcess, command_line: list[str]) -> None:
        self._process = process
        self.pid: int = process.pid
        self.args = command_line

    @property
    def returncode(self) -> int | None:
        return self._process.exitcode

    def poll(self) -> int | None:
        return self._process.exitcode

    def wait(self, timeout: float | None = None) -> int:
        self._process.join(timeout)
        code = self._process.exitcode
        if code is None:
            raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
        return code

    def signal_group(self, sig: int) -> None:
        try:
            os.killpg(self.pid, sig)
        except ProcessLookupError:  # not yet its own group leader (just forked): the process alone
            if self._process.exitcode is None:
                try:
                    os.kill(self.pid, sig)
                except ProcessLookupError:
                    pass


class ForkServer:
    """One host's fork server: `start()` at once (its imports run while the router starts), then
    `launch()` each role; `pid` for its memory."""

    def __init__(self) -> None:
        self._context = multiprocessing.get_context("forkserver")

    def start(self, modules: list[str], title: str = "risnoma fork-server") -> None:
        """Spawn the server; it imports `modules` (the roles' own) and `PRELOAD` in the background
        (the first `launch` waits for them). `title`: its command line in `ps`."""
        self._context.set_forkserver_preload([*modules, PRELOAD])
        server_env = {**ONE_THREAD, TITLE: title}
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
        return multiprocessing.forkserver._forkserver._forkserver_pid  # noqa: SLF001

    def launch(self, command_line: list[str], log_path: Path, env: dict[str, str], nice: int = 0) -> ForkedProcess:
        """Fork `risnoma <command_line>` with its output appended to `log_path`."""
        process = self._context.Process(target=_run_role, args=(command_line, str(log_path), env, nice),
                                        name=" ".join(command_line[:1]), daemon=True)
        process.start()
        return ForkedProcess(process, command_line)

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the server once the roles forked from it have stopped: close its pipe from here (it
        exits at the pipe's end), wait up to `timeout_s`, then kill it."""
        server = multiprocessing.forkserver._forkserver  # noqa: SLF001 (its own `_stop` waits without a limit)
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
