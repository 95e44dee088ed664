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

import logging
import os
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

from risnoma.bus import files

log = logging.getLogger(__name__)

_HEADER = struct.Struct("<II")
MAX_RECORD = 1 << 30


class DurableLog:
    """Append-only segments of records in `folder`; one writer (the replay's main thread)."""

    def __init__(self, folder: Path, segment_bytes: int = 64 << 20) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.segment_bytes = segment_bytes
        self.torn = 0
        indices = self.indices()
        self.index = (indices[-1] + 1) if indices else 0  # never append to a file a crash may have cut
        self._file = open(self._path(self.index), "ab")
        self.unsynced = 0  # records appended since the last sync
        self.synced_records = 0

    def _path(self, index: int) -> Path:
        return self.folder / f"{index:08d}.seg"

    def indices(self) -> list[int]:
        """Indices of the segments on disk, oldest first."""
        return sorted(int(p.stem) for p in self.folder.glob("*.seg") if p.stem.isdigit())

    def bytes_on_disk(self) -> int:
        return sum(self._path(i).stat().st_size for i in self.indices() if self._path(i).exists())

    def append(self, data: bytes) -> None:
        """Add one record (buffered: durable after the next `sync`)."""
        if len(data) > MAX_RECORD:
            raise ValueError(f"a log record of {len(data)} bytes exceeds {MAX_RECORD}")
        self._file.write(_HEADER.pack(len(data), zlib.crc32(data)))
        self._file.write(data)
        self.unsynced += 1
        if self._file.tell() >= self.segment_bytes:
            self.sync()
            self._next()

    def sync(self) -> int:
        """Flush and fsync what was appended; returns how many records that made durable."""
        if not self.unsynced:
            return 0
        self._file.flush()
        os.fsync(self._file.fileno())
        n, self.unsynced = self.unsynced, 0
        self.synced_records += n
        return n

    def _next(self) -> None:
        self._file.close()
        self.index += 1
        self._file = open(self._path(self.index), "ab")
        files.fsync_dir(self.folder)  # the new file's name is durable too

    def roll(self) -> int:
        """Sync, then start a new segment (unless the open one is still empty); returns its index
        (what a checkpoint replays from)."""
        self.sync()
        if self._file.tell() > 0:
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
        self._file.close()


__all__ = ["DurableLog"]
