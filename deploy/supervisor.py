"""Child processes of `risnoma up`: start, watch, restart with back-off, stop in order.

Every child is `python -m deploy.cli <role> ...` in its own process group, with its output in a
log file, one torch/OpenMP thread unless told otherwise, and a parent-death signal (Linux
`PR_SET_PDEATHSIG`), so that even a launcher killed with SIGKILL leaves no process behind.
"""
from __future__ import annotations

import ctypes
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("risnoma.up")


def _child_setup(nice: int):
    def setup() -> None:  # runs in the child between fork and exec
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except OSError:
            pass
        os.setpgrp()
        if nice:
            os.nice(nice)
    return setup


@dataclass
class Child:
    """One role process and its restart history."""

    role: str
    ident: str
    argv: list[str]  # after `risnoma <role>`
    log_dir: Path
    threads: int = 1
    restart: bool = True
    status: bool = True  # the role takes --status-file
    command: str = ""  # the `risnoma` sub-command, when it is not the role's name
    nice: int = 0  # CPU niceness: actors yield the cores to the learner and the replay
    proc: subprocess.Popen | None = None
    incarnation: int = 0
    restarts: int = 0
    up_since: float = 0.0
    restart_at: float | None = None
    backoff_s: float = 1.0
    exit_codes: list[int] = field(default_factory=list)
    stopping: bool = False

    @property
    def name(self) -> str:
        return f"{self.role}-{self.ident}"

    def status_path(self, status_dir: Path) -> Path:
        return status_dir / f"{self.name}.{self.incarnation}.json"

    def start(self, status_dir: Path) -> None:
        self.incarnation += 1
        self.up_since = time.monotonic()
        argv = [*self.argv, "--status-file", str(self.status_path(status_dir))] if self.status else list(self.argv)
        env = dict(os.environ, OMP_NUM_THREADS=str(self.threads), MKL_NUM_THREADS=str(self.threads),
                   OPENBLAS_NUM_THREADS=str(self.threads), PYTHONUNBUFFERED="1")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        out = open(self.log_dir / f"{self.name}.log", "ab")
        command = self.command or self.role
        out.write(f"\n=== start {self.incarnation}: risnoma {command} {' '.join(argv)}\n".encode())
        out.flush()
        self.proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", command, *argv], stdout=out,
                                     stderr=subprocess.STDOUT, env=env, preexec_fn=_child_setup(self.nice))
        out.close()
        log.info("started %s (pid %d)", self.name, self.proc.pid)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            assert self.proc is not None
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def stop(self, timeout_s: float) -> int | None:
        """SIGTERM, wait up to timeout_s, then SIGKILL. Returns the exit code."""
        self.stopping = True
        if self.proc is None:
            return None
        self.signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s: killing it", self.name, timeout_s)
            self.signal(signal.SIGKILL)
            return self.proc.wait()


class Supervisor:
    """Keeps children running: a child that dies unasked is restarted after a growing pause."""

    def __init__(self, status_dir: Path, max_backoff_s: float = 30.0) -> None:
        self.children: list[Child] = []
        self.status_dir = status_dir
        self.max_backoff_s = max_backoff_s
        self.events: list[str] = []

    def add(self, child: Child, start: bool = True) -> Child:
        self.children.append(child)
        if start:
            child.start(self.status_dir)
        return child

    def poll(self) -> None:
        """Restart crashed children whose back-off has passed; note what happened."""
        now = time.monotonic()
        for c in self.children:
            if c.stopping or c.proc is None or not c.restart:
                continue
            code = c.proc.poll()
            if code is None:
                if now - c.up_since > 60:
                    c.backoff_s = 1.0  # a minute up resets the back-off
                continue
            if code == 0 and c.restart_at is None:
                continue  # finished its work (a learner that reached its updates)
            if c.restart_at is None:
                c.exit_codes.append(code)
                c.restart_at = now + c.backoff_s
                self.events.append(f"{c.name} exited with {code}; restart in {c.backoff_s:.0f} s")
                log.warning("%s exited with %s; restarting in %.0f s", c.name, code, c.backoff_s)
            elif now >= c.restart_at:
                c.restarts += 1
                c.backoff_s = min(self.max_backoff_s, c.backoff_s * 2)
                c.restart_at = None
                c.start(self.status_dir)
                self.events.append(f"{c.name} restarted (restart {c.restarts})")

    def by_role(self, role: str) -> list[Child]:
        return [c for c in self.children if c.role == role]

    def stop(self, roles: list[str], timeout_s: float = 20.0) -> None:
        """Stop every child of `roles`, all signalled first, then each waited for."""
        group = [c for c in self.children if c.role in roles]
        for c in group:
            c.stopping = True
            c.signal(signal.SIGTERM)
        for c in group:
            code = c.stop(timeout_s)
            log.info("%s stopped (%s)", c.name, code)

    def kill_all(self) -> None:
        for c in self.children:
            c.stopping = True
            c.signal(signal.SIGKILL)
            if c.proc is not None:
                c.proc.wait()
