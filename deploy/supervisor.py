"""Child processes of `risnoma up`: start, watch, restart with back-off, stop in order.

Every child is `python -m risnoma.deploy.cli <role> ...` (or the same command forked from the host's
fork server, `deploy.forkserver`) in its own process group, with its output in a log file, one
torch/OpenMP thread unless told otherwise, and a parent-death signal (Linux `PR_SET_PDEATHSIG`),
so that even a launcher killed with SIGKILL leaves no process behind.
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
from typing import Any, Protocol

from risnoma.bus.role.options import read_status

log = logging.getLogger("risnoma.up")


def pss_mb(pid: int) -> float | None:
    """A process's proportional set size in MB (shared pages split among their users: what a role
    really costs a host), from /proc/PID/smaps_rollup; None where it cannot be read."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


class ChildProcess(Protocol):
    """What the supervisor uses of a child's process: `subprocess.Popen`'s pid, poll, wait and
    returncode, plus `signal_group` (GroupPopen, deploy.forkserver's ForkedProcess, and
    deploy.ray_placement's RayProcess)."""

    pid: int

    @property
    def returncode(self) -> int | None: ...

    def poll(self) -> int | None: ...

    def wait(self, timeout: float | None = None) -> int: ...

    def signal_group(self, sig: int) -> None: ...


class GroupPopen(subprocess.Popen):
    """A local child: `subprocess.Popen` plus `signal_group` (the child leads its own process group)."""

    def signal_group(self, sig: int) -> None:
        try:
            os.killpg(self.pid, sig)
        except ProcessLookupError:
            pass


def child_setup(nice: int, idle: bool = False):
    """What a role's process does first, before exec or before the forked role runs: die with its
    parent (SIGTERM), lead its own process group, take its CPU share (`nice`; `idle`: SCHED_IDLE,
    run only on CPU time no other process wants)."""

    def setup() -> None:  # runs in the child after the fork (before exec, or before the forked role)
        parent = os.getppid()
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except OSError:
            pass
        if os.getppid() != parent:  # the parent died before the parent-death signal was set: it will never come
            os._exit(1)
        os.setpgrp()
        if nice:
            os.nice(nice)
        if idle:
            try:
                os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            except OSError:  # a sandbox that refuses it: the role runs at its niceness alone
                pass

    return setup


def start_child(
    command_line: list[str],
    log_path: Path,
    env: dict[str, str],
    forks: Any = None,
    nice: int = 0,
    idle: bool = False,
    fresh: list[str] | None = None,
) -> ChildProcess:
    """`risnoma <command_line>` in its own process group (child_setup), its output appended to
    `log_path`: forked from `forks` (a deploy.forkserver.ForkServer, torch already loaded) where
    given, else a fresh interpreter running `fresh` (default `python -m risnoma.deploy.cli
    <command_line>`)."""
    if forks is not None:
        return forks.launch(command_line, log_path, env, nice, idle)
    with open(log_path, "ab") as out:
        return GroupPopen(
            fresh or [sys.executable, "-m", "risnoma.deploy.cli", *command_line],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
            preexec_fn=child_setup(nice, idle),
        )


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
    idle: bool = False  # SCHED_IDLE: only CPU time no other process wants (actors beside a learner)
    proc: ChildProcess | None = None
    incarnation: int = 0
    restarts: int = 0
    up_since: float = 0.0
    restart_at: float | None = None
    backoff_s: float = 1.0
    exit_codes: list[int] = field(default_factory=list)
    stopping: bool = False
    term_sent: bool = False  # this incarnation has had its one SIGTERM
    stop_record: dict | None = None  # how the last incarnation stopped (Child.wait)
    crashes: list[str] = field(default_factory=list)  # why each unasked exit happened
    launcher: Any = None  # None: a local process; else what places it elsewhere (deploy.ray_placement)
    forks: Any = None  # a local process forked from this deploy.forkserver.ForkServer; None: its own interpreter
    node: str = ""  # where it runs, when placed elsewhere

    @property
    def name(self) -> str:
        return f"{self.role}-{self.ident}"

    def status_path(self, status_dir: Path, incarnation: int = 0) -> Path:
        """Its status file (of this incarnation, or of `incarnation`)."""
        return status_dir / f"{self.name}.{incarnation or self.incarnation}.json"

    def statuses(self, status_dir: Path) -> list[dict]:
        """The status file of each incarnation, oldest first (those not written yet left out)."""
        docs = [read_status(self.status_path(status_dir, k)) for k in range(1, self.incarnation + 1)]
        return [d for d in docs if d]

    @property
    def log_path(self) -> Path:
        return self.log_dir / f"{self.name}.log"

    def cmdline(self, argv: list[str]) -> list[str]:
        """The process's command line (`python -m risnoma.deploy.cli <command> ...`)."""
        return [sys.executable, "-m", "risnoma.deploy.cli", self.command or self.role, *argv]

    def start(self, status_dir: Path) -> None:
        self.incarnation += 1
        self.up_since = time.monotonic()
        self.term_sent = False
        self.stop_record = None
        argv = [*self.argv, "--status-file", str(self.status_path(status_dir))] if self.status else list(self.argv)
        env = dict(
            os.environ,
            OMP_NUM_THREADS=str(self.threads),
            MKL_NUM_THREADS=str(self.threads),
            OPENBLAS_NUM_THREADS=str(self.threads),
            PYTHONUNBUFFERED="1",
        )
        self.log_dir.mkdir(parents=True, exist_ok=True)
        cmd = self.cmdline(argv)
        with open(self.log_path, "ab") as out:
            out.write(f"\n=== start {self.incarnation}: {' '.join(cmd[2:] if cmd[1:2] == ['-m'] else cmd)}\n".encode())
        if self.launcher is not None:
            threads = {
                k: env[k] for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "PYTHONUNBUFFERED")
            }
            self.proc = self.launcher.launch(self, cmd, threads, self.status_path(status_dir) if self.status else None)
            return
        self.proc = start_child(
            [self.command or self.role, *argv], self.log_path, env, self.forks, self.nice, self.idle, fresh=cmd
        )
        log.info("started %s (pid %d)", self.name, self.proc.pid)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            assert self.proc is not None
            self.proc.signal_group(sig)

    def last_error(self) -> str:
        """The last line of this child's log that says what went wrong (or its last line)."""
        try:
            with open(self.log_path, "rb") as f:
                f.seek(max(0, f.seek(0, 2) - 16384))
                lines = [ln.strip() for ln in f.read().decode(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        lines = [ln for ln in lines if not ln.startswith("=== start")]
        for ln in reversed(lines):
            if "Error" in ln or "Exception" in ln or " ERROR " in ln or "Fatal" in ln:
                return ln[:300]
        return lines[-1][:300] if lines else ""

    def terminate(self) -> None:
        """Ask the child to stop: exactly one SIGTERM per incarnation (a second one would make the
        role exit at once, without its cleanup; `setup_process`)."""
        self.stopping = True
        if self.term_sent or not self.alive():
            return
        self.term_sent = True
        self.signal(signal.SIGTERM)

    def wait(self, timeout_s: float) -> dict:
        """Wait for the child after `terminate`, SIGKILL it after `timeout_s`, and record how it
        stopped: {"exit": code, "clean": bool, "why": text} (kept from the first stop)."""
        if self.stop_record is not None:
            return self.stop_record
        if self.proc is None:
            self.stop_record = {"exit": None, "clean": True, "why": "never started"}
            return self.stop_record
        asked = self.term_sent
        killed = False
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s: killing it", self.name, timeout_s)
            self.signal(signal.SIGKILL)
            code, killed = self.proc.wait(), True
        if killed:
            why = f"did not stop within {timeout_s:.0f} s of SIGTERM: killed (see {self.log_path})"
        elif not asked:
            why = "had finished before the stop" if code == 0 else f"had exited with {code} before the stop"
        elif code == 0:
            why = "stopped cleanly"
        elif code == 130:
            why = f"exited at once on a second stop signal, without its cleanup (see {self.log_path})"
        elif code < 0:
            why = f"killed by {signal.Signals(-code).name} while stopping (see {self.log_path})"
        else:
            why = f"exited with {code} while stopping (a stop deadline passed or cleanup failed: see {self.log_path})"
        self.stop_record = {"exit": code, "clean": code == 0 and not killed, "why": why}
        return self.stop_record

    def stop(self, timeout_s: float) -> int | None:
        """SIGTERM once, wait up to timeout_s, then SIGKILL. Returns the exit code."""
        self.terminate()
        return self.wait(timeout_s)["exit"]


class Supervisor:
    """Keeps children running: a child that dies unasked is restarted after a growing pause."""

    def __init__(self, status_dir: Path, max_backoff_s: float = 30.0) -> None:
        self.children: list[Child] = []
        self.status_dir = status_dir
        self.max_backoff_s = max_backoff_s
        self.events: list[str] = []
        self.failures: list[str] = []  # what went wrong outside any one child (the fork server died)

    def add(self, child: Child) -> Child:
        self.children.append(child)
        child.start(self.status_dir)
        return child

    def check_fork_servers(self) -> None:
        """A fork server that died took its roles with it (each stops on its parent-death SIGTERM;
        `poll` sees exit 255 once it is gone and restarts it): say why, once, in the problems of
        the run, and start a new server now (its imports run during the back-off)."""
        servers = {id(c.forks): c.forks for c in self.children if c.forks is not None}
        for forks in servers.values():
            if forks.pid is None or forks.alive():
                continue
            why = f"the fork server (pid {forks.pid}) died: every role forked from it stopped"
            log.error("%s", why)
            self.failures.append(why)
            self.events.append(why)
            forks.restart()

    def poll(self) -> None:
        """Restart crashed children whose back-off has passed (and a dead fork server at once);
        note what happened."""
        self.check_fork_servers()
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
                how = f"killed by {signal.Signals(-code).name}" if code < 0 else f"exited with {code}"
                error = c.last_error() if code > 0 else ""
                c.crashes.append(f"{how}{': ' + error if error else ''}")
                self.events.append(
                    f"{c.name} {how}{' (' + error + ')' if error else ''}; log {c.log_path}; "
                    f"restart in {c.backoff_s:.0f} s"
                )
                log.warning("%s %s; restarting in %.0f s", c.name, how, c.backoff_s)
            elif now >= c.restart_at:
                c.restarts += 1
                c.backoff_s = min(self.max_backoff_s, c.backoff_s * 2)
                c.restart_at = None
                c.start(self.status_dir)
                self.events.append(f"{c.name} restarted (restart {c.restarts})")

    def sample_memory(self, peaks: dict[str, float], forks: Any = None) -> None:
        """Each local child's PSS now into `peaks` (name -> MB, the highest seen), and the fork
        server's as "fork-server" (what its roles share is split among them and it). Children
        placed on other hosts are not read."""
        pids = {c.name: c.proc.pid for c in self.children if c.launcher is None and c.proc is not None and c.alive()}
        if forks is not None and forks.pid is not None:
            pids["fork-server"] = forks.pid
        for name, pid in pids.items():
            value = pss_mb(pid)
            if value is not None:
                peaks[name] = max(value, peaks.get(name, 0.0))

    def by_role(self, role: str) -> list[Child]:
        return [c for c in self.children if c.role == role]

    def stop(self, roles: list[str], timeout_s: float = 20.0) -> None:
        """Stop every child of `roles`: each sent one SIGTERM first, then each waited for (and
        SIGKILLed after `timeout_s`). Children already stopped keep their first record."""
        group = [c for c in self.children if c.role in roles]
        for c in group:
            c.terminate()
        for c in group:
            record = c.wait(timeout_s)
            log.info("%s: %s (%s)", c.name, record["why"], record["exit"])

    def problems(self) -> list[str]:
        """What makes the run a failed one: every restart (with why), every unclean stop, and
        `failures`."""
        out = list(self.failures)
        for c in self.children:
            for k, crash in enumerate(c.crashes, 1):
                out.append(
                    f"{c.name} crashed ({crash}); "
                    + ("restarted" if k <= c.restarts else "not restarted")
                    + f"; log {c.log_path}"
                )
            record = c.stop_record
            crash_listed = c.restart_at is not None  # it crashed and waited for its restart: listed above
            if record is not None and not record["clean"] and not crash_listed:
                out.append(f"{c.name} {record['why']}")
        return out
