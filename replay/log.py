"""The replay's write-ahead log: every accepted transition batch's bytes, as they arrived, on disk
before it is acknowledged.

Segments `<folder>/<index>.seg` (index 0, 1, ...) hold records `[length u32][crc32 u32][bytes]`,
appended in arrival order. `sync()` flushes and fsyncs (the replay calls it every ~100 ms or N
batches, then acknowledges what is synced). A checkpoint of the buffer calls `roll()` first, stores
the new segment's index in the checkpoint, and `drop_before(index)` once it is written: a restart
loads the checkpoint and replays the segments from that index, so the log holds what came since
the last checkpoint only (disk is bounded by the checkpoint interval, and by `max_bytes`, beyond
which the replay checkpoints early). No pickle: the records are the bus's own messages.

A record cut by a crash (short, or its CRC does not match) ends the segment it is in: what comes
before it is replayed, the rest of that file is cut off (counted in `torn`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import time
import zlib
from collections.abc import Iterator
from pathlib import Path

from risnoma.bus.role import files

log = logging.getLogger(__name__)

_HEADER = struct.Struct("<II")
MAX_RECORD = 1 << 30


class DurableLog:
    """Append-only segments of records in `folder`; one writer (the replay's main thread).

    A write or fsync that fails (ENOSPC: the disk is full) puts the log in the `error` state: the
    records since the last good sync and every one appended after stay in memory (`held`), nothing
    more is durable (the replay stops acknowledging), and every `retry_s` a `sync` cuts the segment
    back to its last synced byte and writes them again; once that succeeds the log goes on."""

    def __init__(self, folder: Path, segment_bytes: int = 64 << 20, retry_s: float = 1.0) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.segment_bytes = segment_bytes
        self.torn = 0
        indices = self.indices()
        self.index = (indices[-1] + 1) if indices else 0  # never append to a file a crash may have cut
        self._file = open(self._path(self.index), "ab")
        self.unsynced = 0  # records appended since the last sync
        self.synced_records = 0
        self._synced_at = 0  # bytes of the open segment that are on disk
        self._pending: list[bytes] = []  # the records since the last sync, to write again after a failure
        self.error: str | None = None  # why the log cannot write now (None: it can)
        self.failures = 0  # failed writes and retries
        self._retry_s, self._retry_at = retry_s, 0.0

    def _path(self, index: int) -> Path:
        return self.folder / f"{index:08d}.seg"

    def indices(self) -> list[int]:
        """Indices of the segments on disk, oldest first."""
        return sorted(int(p.stem) for p in self.folder.glob("*.seg") if p.stem.isdigit())

    def bytes_on_disk(self) -> int:
        return sum(self._path(i).stat().st_size for i in self.indices() if self._path(i).exists())

    @property
    def held(self) -> int:
        """Records appended but not on disk (while `error` is set, all that wait for the disk)."""
        return len(self._pending)

    def append(self, data: bytes) -> None:
        """Add one record (buffered: durable after the next `sync`)."""
        if len(data) > MAX_RECORD:
            raise ValueError(f"a log record of {len(data)} bytes exceeds {MAX_RECORD}")
        self._pending.append(data)
        self.unsynced += 1
        if self.error is not None:
            return
        try:
            self._write(data)
            if self._file.tell() >= self.segment_bytes:
                self.sync()
                if self.error is None:
                    self._next()
        except OSError as exc:
            self._failed(exc)

    def _write(self, data: bytes) -> None:
        self._file.write(_HEADER.pack(len(data), zlib.crc32(data)))
        self._file.write(data)

    def sync(self) -> int:
        """Flush and fsync what was appended; returns how many records that made durable (in the
        `error` state: retries, at most every `retry_s`)."""
        if self.error is not None:
            return self._recover()
        if not self.unsynced:
            return 0
        try:
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError as exc:
            self._failed(exc)
            return 0
        return self._synced()

    def _synced(self) -> int:
        n, self.unsynced = self.unsynced, 0
        self.synced_records += n
        self._pending.clear()
        self._synced_at = self._file.tell()
        return n

    def _failed(self, exc: OSError) -> None:
        path = self._path(self.index)
        if self.error is None:
            log.error(
                "replay log %s: %s (%s bytes free): %d record(s) held in memory, nothing new acknowledged "
                "until it writes again (retrying every %g s)",
                path,
                exc.strerror or exc,
                files.free_bytes(self.folder),
                len(self._pending),
                self._retry_s,
            )
        self.error = f"{path}: {exc.strerror or exc}"
        self.failures += 1
        self._retry_at = time.monotonic() + self._retry_s
        with contextlib.suppress(OSError):  # closes the file even when its flush fails
            self._file.close()

    def _recover(self) -> int:
        """Cut the open segment back to its last synced byte and write the held records again."""
        if time.monotonic() < self._retry_at:
            return 0
        path = self._path(self.index)
        try:
            with contextlib.suppress(OSError):
                self._file.close()
            if path.exists():
                os.truncate(path, self._synced_at)
            self._file = open(path, "ab")
            for data in self._pending:
                self._write(data)
            self._file.flush()
            os.fsync(self._file.fileno())
            files.fsync_dir(self.folder)
        except OSError as exc:
            self._failed(exc)
            with contextlib.suppress(OSError):
                if path.exists():
                    os.truncate(path, self._synced_at)  # give back what the retry took
            return 0
        log.warning("replay log %s writes again: the %d record(s) held in memory are on disk", path, len(self._pending))
        self.error = None
        return self._synced()

    def _next(self) -> None:
        self._file.close()
        self.index += 1
        self._synced_at = 0
        try:
            self._file = open(self._path(self.index), "ab")
            files.fsync_dir(self.folder)  # the new file's name is durable too
        except OSError as exc:  # no room for a new file: retried as a failed write is
            self._failed(exc)

    def roll(self) -> int:
        """Sync, then start a new segment (unless the open one is still empty); returns its index
        (what a checkpoint replays from)."""
        self.sync()
        if self.error is None and self._file.tell() > 0:
            self._next()
        return self.index

    def drop_before(self, index: int) -> int:
        """Delete the segments older than `index` (a checkpoint holds them now); returns how many."""
        dropped = 0
        for i in self.indices():
            if i < index:
                self._path(i).unlink(missing_ok=True)
                files.crash_point(f"dropped segment {i}")
                dropped += 1
        if dropped:
            files.fsync_dir(self.folder)
        return dropped

    def read(self, start: int = 0) -> Iterator[bytes]:
        """Every record of the segments from index `start` on, in order (the open one's synced
        part included). A torn record ends its segment: the file is cut there."""
        if self.error is None:
            self._file.flush()
        for i in self.indices():
            if i < start:
                continue
            path = self._path(i)
            good = 0
            with open(path, "rb") as f:
                while True:
                    head = f.read(_HEADER.size)
                    if not head:
                        break
                    if len(head) < _HEADER.size:
                        self._tear(path, good, "a cut record header")
                        break
                    length, crc = _HEADER.unpack(head)
                    data = f.read(length) if length <= MAX_RECORD else b""
                    if len(data) != length or zlib.crc32(data) != crc:
                        self._tear(path, good, "a cut or corrupt record")
                        break
                    good = f.tell()
                    yield data

    def _tear(self, path: Path, good: int, what: str) -> None:
        self.torn += 1
        log.warning(
            "%s: %s at byte %d (a crash while writing): replaying what came before, cutting the rest", path, what, good
        )
        if path != self._path(self.index):
            os.truncate(path, good)

    def close(self) -> None:
        self.sync()
        with contextlib.suppress(OSError):  # a log that cannot write: what it holds was never acknowledged
            self._file.close()


__all__ = ["DurableLog"]
