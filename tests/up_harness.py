"""What the system tests do to a running `risnoma up`: start it on the small test configuration,
drive a script against it, wait for its status files, Ctrl-C it, read its summary and capture, and
find what it left running. Shared by tests/test_system_up.py and tests/test_system_faults.py."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

from risnoma.bus.role.options import read_status
from risnoma.bus.testing import free_port, small_system_config
from risnoma.deploy.up_config import up_command

TEST_CONFIG = small_system_config()


def _cmdline(pid: int) -> bytes:
    """A process's command line, its arguments joined by spaces (b"" once it has exited)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
    except OSError:
        return b""


def processes_with(marker: str) -> list[int]:
    """Processes (this one aside) whose command line holds `marker`."""
    me = os.getpid()
    return [
        int(e.name)
        for e in Path("/proc").iterdir()
        if e.name.isdigit() and int(e.name) != me and marker.encode() in _cmdline(int(e.name))
    ]


def up(tmp_path: Path, run: str, *flags: str, port: int = 0) -> subprocess.Popen:
    config = tmp_path / "system.toml"
    config.write_text(TEST_CONFIG)
    cmd = up_command(config, run, tmp_path / run, *flags, port=port or free_port())
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finish(proc: subprocess.Popen, run: str, timeout: float = 540) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        for pid in processes_with(run):
            os.kill(pid, signal.SIGKILL)
    return out


def drive(proc: subprocess.Popen, run: str, tmp_path: Path, script=None, interrupt: bool = True):  # type: ignore[no-untyped-def]
    """Run `script()` (waits, kills, forged messages) against a running `up`, then Ctrl-C it (when
    `interrupt`) and wait for it to end; if anything fails, kill it and what it started. Returns
    its output, its summary.json ({} when it wrote none) and what `script` returned."""
    try:
        result = script() if script is not None else None
        if interrupt:
            proc.send_signal(signal.SIGINT)  # Ctrl-C, as a person would
    except BaseException:
        proc.kill()
        finish(proc, run)
        raise
    out = finish(proc, run)
    path = tmp_path / run / "summary.json"
    return out, (json.loads(path.read_text()) if path.exists() else {}), result


def assert_capture_sound(capture: Path) -> set[str]:
    """The seeking reader loads the capture's summary (a cut file raises here); its topics."""
    from mcap.reader import make_reader

    with open(capture, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None, f"{capture} has no summary"
    return {ch.topic for ch in summary.channels.values()}


def assert_stopped_cleanly(summary: dict) -> None:
    for name, record in summary["stops"].items():
        assert record["clean"] and record["exit"] == 0, (name, record)


def counter(status: Path, name: str, counter: str) -> int:
    doc = read_status(status / f"{name}.json") or {}
    return int(doc.get("counters", {}).get(counter, 0))


def versions(status: Path, name: str) -> list[int]:
    """The weights versions the actor `name`'s transitions were made with (its status file's)."""
    doc = read_status(status / f"{name}.json") or {}
    return list(doc.get("counters", {}).get("weights_versions", []))


def accepted(status: Path, name: str, actor: str) -> int:
    """What the replay `name` stored from actor id `actor` (its status file's accepted_by_actor)."""
    doc = read_status(status / f"{name}.json") or {}
    return int(doc.get("counters", {}).get("accepted_by_actor", {}).get(actor, 0))


def wait_for(proc: subprocess.Popen, what: str, cond, timeout: float = 240) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not cond():
        assert proc.poll() is None, f"`risnoma up` ended while waiting for {what}:\n{proc.communicate()[0]}"
        assert time.monotonic() < deadline, f"no {what} within {timeout:.0f} s"
        time.sleep(0.5)


def command_pids(run: str, command: bytes) -> list[int]:
    """Processes of `run` whose command is `command` (recorder and predictor keep no status file)."""
    return [pid for pid in processes_with(run) if command in _cmdline(pid).split()[2:4]]
