"""Files that survive a crash and a power cut, for every role that keeps state on disk (the
replay's checkpoint and log, the learner's checkpoint).

A rename is atomic but not durable until its directory is fsynced, and a file's bytes are not on
the disk until the file is: without both, a power cut after a checkpoint's rename can leave the
new name pointing at empty files while the log segments it replaced are already deleted. So:

- `write_durable(path, data)`: write, flush, fsync the file.
- `swap_in(tmp, path, old)`: a finished folder `tmp` (its files written with `write_durable`) put
  at `path`: `tmp` fsynced, the previous `path` renamed to `old`, `tmp` renamed to `path`, the
  parent fsynced, and only then `old` removed. A reader that finds no `path` looks for `old`.
- `fsync_dir(folder)`: make the names in `folder` (created, renamed, deleted) durable.

`crash_point(step)` marks each step; it does nothing, and tests replace it to stop a writer at
that step (tests/test_checkpoint_crash.py kills the replay's checkpoint at every one).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def crash_point(step: str) -> None:
    """A named step of a durable write (a no-op: tests replace it to crash there)."""


def free_bytes(folder: Path) -> int | str:
    """Bytes free on the file system of `folder` ("unknown" when it cannot be read), for errors
    that say why a write failed."""
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return "unknown"


def fsync_dir(folder: Path) -> None:
    """fsync the directory `folder`: what was created, renamed or deleted in it is durable."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_durable(path: Path, data: bytes | str) -> None:
    """Write `data` to `path` (replacing it) and fsync the file."""
    with open(path, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
        f.flush()
        os.fsync(f.fileno())
    crash_point(f"wrote {path.name}")


def swap_in(tmp: Path, path: Path, old: Path) -> None:
    """Put the finished folder `tmp` at `path` durably; the previous `path` stays as `old` until
    the new one is on disk, then is removed."""
    fsync_dir(tmp)
    crash_point("tmp synced")
    if path.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(path, old)
        crash_point("old set aside")
    os.replace(tmp, path)
    crash_point("new in place")
    fsync_dir(path.parent)
    crash_point("parent synced")
    shutil.rmtree(old, ignore_errors=True)
    crash_point("old removed")


__all__ = ["crash_point", "free_bytes", "fsync_dir", "write_durable", "swap_in"]
