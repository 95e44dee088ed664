"""What the benchmarks that launch whole runs share: the system configuration with `--set`
changes, and a child command run under a wall cap that is stopped with what it started when the
cap passes or when the benchmark itself is interrupted (SIGINT or SIGTERM: nothing is left behind).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import IO, Any

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy" / "local.toml"


def override(data: dict, setting: str) -> None:
    """Apply one `SECTION.KEY=VALUE` (VALUE in TOML syntax; a bare word is a string) to `data`."""
    import tomllib

    name, sep, raw = setting.partition("=")
    section, dot, key = name.strip().rpartition(".")
    if not sep or not dot or not key:
        raise SystemExit(f"--set {setting!r}: expected SECTION.KEY=VALUE, e.g. replay.samples_per_insert=4")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    data.setdefault(section, {})[key] = value


def write_config(path: Path, settings: list[str], tables: dict[str, dict[str, Any]]) -> Path:
    """deploy/local.toml with `settings` applied, then `tables` merged in, written to `path`."""
    import tomllib

    import tomli_w

    data = tomllib.loads(DEPLOY.read_text())
    for setting in settings:
        override(data, setting)
    for section, values in tables.items():
        data.setdefault(section, {}).update(values)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(tomli_w.dumps(data).encode())
    return path


def train_command(config: Path, seed: int, frames: int, out: Path, *flags: str) -> list[str]:
    """The command line of `risnoma train` on `config` with this interpreter, no final evaluation and
    no progress bar (what the benchmarks launch beside `deploy.up_config.up_command`)."""
    return [
        sys.executable,
        "-m",
        "risnoma.deploy.cli",
        "train",
        "--config",
        str(config),
        "--seed",
        str(seed),
        "--frames",
        str(frames),
        "--out",
        str(out),
        "--eval-episodes",
        "0",
        "--no-progress",
        *flags,
    ]


def stop_on_signals() -> None:
    """SIGINT and SIGTERM raise KeyboardInterrupt, so that `run_capped` stops its child. SIGINT
    explicitly: a process started in the background of a shell (`cmd &`) inherits it ignored."""

    def _raise(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, _raise)
    signal.signal(signal.SIGINT, _raise)


def _stop(proc: subprocess.Popen, grace_s: float) -> None:
    """SIGINT to the child (a clean stop, as a person would: it stops what it started; one signal,
    not one to its whole group, which would reach its roles twice), then SIGKILL to its whole
    process group after `grace_s`, and to whatever of the group is left in any case."""
    try:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def run_capped(cmd: list[str], log: IO[str], cap_s: float, grace_s: float = 180.0) -> tuple[int, float]:
    """Run `cmd` in its own session, output to `log`; SIGINT it at `cap_s` (it stops itself
    cleanly); on an interrupt of this process, stop it the same way and re-raise.
    Returns (exit status, wall seconds from launch)."""
    launched = time.time()
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        proc.wait(timeout=cap_s)
    except subprocess.TimeoutExpired:
        _stop(proc, grace_s)
    except BaseException:
        _stop(proc, min(grace_s, 60.0))
        raise
    else:
        _stop(proc, 0)  # it ended by itself: nothing it started may outlive it
    return proc.returncode, time.time() - launched


class DeliveryWitness:
    """A plain Zenoh client that counts what the router delivers on `keys`, only messages that carry
    `tag` as their attachment (the roles ignore attachments). `put` returns once a message is queued
    in the sender, and a session closed with messages still queued discards them: a sender of
    hostile messages waits on this (`wait`) before it closes, and what a receiver must count is what
    was delivered, not what was sent."""

    def __init__(self, endpoint: str, keys: list[str], tag: bytes) -> None:
        import zenoh

        from risnoma.bus.testing import plain_zenoh_config

        self.tag = tag
        self.counts: dict[str, int] = {}  # key -> tagged messages delivered
        self.session = zenoh.open(plain_zenoh_config(endpoint))
        for key in keys:
            self.session.declare_subscriber(key, self._count)

    def _count(self, sample: Any) -> None:
        if sample.attachment is not None and sample.attachment.to_bytes() == self.tag:
            key = str(sample.key_expr)
            self.counts[key] = self.counts.get(key, 0) + 1

    def wait(self, key: str, n: int, timeout_s: float) -> int:
        """Until `n` tagged messages were delivered on `key` (or `timeout_s` passed); how many were."""
        deadline = time.monotonic() + timeout_s
        while self.counts.get(key, 0) < n and time.monotonic() < deadline:
            time.sleep(0.1)
        return self.counts.get(key, 0)

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> DeliveryWitness:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
