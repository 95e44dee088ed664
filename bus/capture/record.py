"""`risnoma record`: write every message of a run to an MCAP file, bytes exactly as they travelled.

One channel per key, its schema registered once (from the key table, else from the first
message), log time on arrival, publish time from the sender's Zenoh timestamp, zstd chunks.

Bounded memory and a light callback: the Zenoh callback only copies the payload and puts it on a
queue bounded in bytes (``max_queue_bytes``); a writer thread drains it into the file. If the
writer falls behind that far, messages are dropped and counted (never blocking Zenoh).

Crash safety: chunks close at ``chunk_bytes`` (256 KiB uncompressed by default) or after
``chunk_age_s`` (1 s), and the file is flushed after every chunk, so a recorder killed outright
loses at most its last open chunk: under 256 KiB or 1 s of traffic, whichever is less.

Long runs: mcap's Writer keeps one chunk index per chunk in memory until the file is finished
(about 1 KB each, some 20 chunks a second at the default system's traffic), so a capture is split
into parts of at most ``split_bytes`` (1 GiB by default): ``run.mcap``, ``run.2.mcap``, ... Each
part is a complete MCAP file with its own channels and schemas; ``parts`` lists them.

A full disk: the writer keeps ``min_free_bytes`` (64 MiB by default) free on the capture's file
system. Below that (and the chunk in progress) it finishes the part while it still fits (a sound
file: its summary loads), says so once (path, free bytes), and drops and counts what arrives
(``dropped_no_space``) until space returns; then it goes on in the next part. Should a write fail
all the same (something else filled the disk between two looks), the part is left cut at its
last whole chunk (``bus.capture.reading`` reads such a prefix), recording pauses the same way,
and the process keeps running: a full disk is no reason to crash, and no crash loop follows.
"""

from __future__ import annotations

import collections
import logging
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path

import zenoh
from mcap.writer import CompressionType, Writer

from risnoma.bus.net.keys import KEY_SPECS, Keys, kind_of_key
from risnoma.bus.net.session import sample_times
from risnoma.bus.wire.envelope import BusDecodeError, schema_of
from risnoma.bus.wire.schemas import schema_record

log = logging.getLogger(__name__)


def _pattern(keys: Keys, pattern: str) -> zenoh.KeyExpr:
    """A key expression under the run's prefix, or ValueError naming the bad pattern."""
    try:
        return zenoh.KeyExpr(f"{keys.prefix}/{pattern.strip('/')}")
    except zenoh.ZError as exc:
        raise ValueError(f"exclude pattern {pattern!r} is not a key expression: {str(exc).split(' at ')[0]}") from None


class Recorder:
    """Capture ``keys.everything()`` of a session into ``path`` (start, then stop to finish the file)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        path: str | Path,
        *,
        chunk_bytes: int = 256 << 10,
        chunk_age_s: float = 1.0,
        max_queue_bytes: int = 256 << 20,
        exclude: tuple[str, ...] = (),
        split_bytes: int = 1 << 30,
        min_free_bytes: int = 64 << 20,
    ) -> None:
        """`exclude`: key expressions under the run's prefix (e.g. ``replay/batches/**``) to leave out.

        Raises:
            ValueError: an exclude pattern is not a valid key expression.
        """
        if split_bytes <= 0:
            raise ValueError(f"split size must be positive, got {split_bytes} bytes")
        self.session, self.keys, self.path = session, keys, Path(path)
        self.exclude = [_pattern(keys, p) for p in exclude]
        self.split_bytes, self.min_free_bytes = split_bytes, min_free_bytes
        self.parts: list[Path] = []
        self.chunk_bytes, self.chunk_age_s, self.max_queue_bytes = chunk_bytes, chunk_age_s, max_queue_bytes
        self._queue: collections.deque[tuple[str, bytes, int | None, int]] = collections.deque()
        self._queued_bytes = 0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._writer: Writer | None = None  # None: paused, the disk full
        self._space_checked_at, self._written_since_check = 0.0, 0
        self._subscriber: zenoh.Subscriber | None = None
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self.written = 0
        self.written_bytes = 0
        self.dropped = 0
        self.excluded = 0
        self.untimed = 0
        self.dropped_no_space = 0  # arrived while the disk was full
        self.disk_full = False
        self.cut_parts: list[Path] = []  # parts a failed write left without their summary

    # Runs on a Zenoh thread: copy, enqueue, return. No Zenoh calls, no blocking.
    def _on_sample(self, sample: zenoh.Sample) -> None:
        arrival = time.time_ns()
        if self.exclude and any(p.intersects(sample.key_expr) for p in self.exclude):
            self.excluded += 1
            return
        data = sample.payload.to_bytes()
        with self._lock:
            if self._queued_bytes + len(data) > self.max_queue_bytes:
                self.dropped += 1
                return
            self._queued_bytes += len(data)
            self._queue.append((str(sample.key_expr), data, sample_times(sample), arrival))
        self._wake.set()

    def start(
        self,
        subscribe: Callable[[Callable[[zenoh.Sample], None]], zenoh.Subscriber] | None = None,
        unsubscribe: Callable[[zenoh.Subscriber], None] | None = None,
    ) -> Recorder:
        """Open the file, subscribe, and start the writer thread.

        Args:
            subscribe: declares the subscriber on every key given a handler (the recorder role's
                `Role.subscribe_everything`); default: on the session directly.
            unsubscribe: undoes it (`Role.undeclare`); default: the subscriber's own `undeclare`.
        """
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._open_part()
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()
        self._unsubscribe = unsubscribe or (lambda sub: sub.undeclare())
        if subscribe is None:
            self._subscriber = self.session.declare_subscriber(self.keys.everything(), self._on_sample)
        else:
            self._subscriber = subscribe(self._on_sample)
        if self.parts[0] != self.path:
            log.warning(
                "%s exists (a recorder before this one?): recording to %s, leaving it as it is",
                self.path,
                self.parts[0],
            )
        log.info("recording %s to %s", self.keys.everything(), self.parts[0])
        return self

    def stop(self) -> None:
        """Unsubscribe, write what is queued, and finish the file (summary and index)."""
        if self._subscriber is not None:
            self._unsubscribe(self._subscriber)
            self._subscriber = None
        self._stopping.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
            if self._writer is not None:
                try:
                    self._finish_part()
                except OSError as exc:
                    self._cut(exc)
            log.info(
                "wrote %d messages (%.1f MB) to %s; dropped %d (+%d while the disk was full), excluded %d",
                self.written,
                self.written_bytes / 1e6,
                ", ".join(str(p) for p in self.parts),
                self.dropped,
                self.dropped_no_space,
                self.excluded,
            )

    # ---- parts ----------------------------------------------------------------------
    def _part_path(self, n: int) -> Path:
        return self.path if n == 1 else self.path.with_name(f"{self.path.stem}.{n}{self.path.suffix}")

    def _open_part(self) -> None:
        """Start the next part, never over an existing file: a recorder restarted after a crash
        continues in the next free part (run.2.mcap, ...) and the cut one stays as it was."""
        n = getattr(self, "_part_no", 0) + 1
        while self._part_path(n).exists():
            n += 1
        self._part_no = n
        path = self._part_path(n)
        self._file = open(path, "xb")
        self._writer = Writer(self._file, chunk_size=self.chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile="risnoma", library="risnoma bus.capture.record")
        self._channels.clear()
        self._schemas.clear()
        self.parts.append(path)

    def _finish_part(self) -> None:
        assert self._writer is not None
        self._writer.add_metadata(
            "recorder",
            {
                "dropped": str(self.dropped),
                "untimed": str(self.untimed),
                "excluded": str(self.excluded),
                "dropped_no_space": str(self.dropped_no_space),
                "exclude": " ".join(str(p) for p in self.exclude),
                "part": str(len(self.parts)),
            },
        )
        self._writer.finish()
        self._writer = None
        self._file.close()

    # ---- a full disk ----------------------------------------------------------------
    def _free(self) -> int:
        return shutil.disk_usage(self.path.parent).free

    def _room_left(self, item_bytes: int) -> bool:
        """Whether the part may take `item_bytes` more: enough free beside ``min_free_bytes`` for
        the chunk in progress, this item and the summary. Looked at every quarter chunk."""
        self._written_since_check += item_bytes
        if self._written_since_check < self.chunk_bytes // 4 and item_bytes < self.chunk_bytes // 4:
            return True
        self._written_since_check = 0
        return self._free() >= self.min_free_bytes + 2 * self.chunk_bytes + item_bytes

    def _pause(self) -> None:
        """The disk is nearly full: finish the part while it fits, then drop until space returns."""
        part, free = self.parts[-1], self._free()
        try:
            self._finish_part()
        except OSError as exc:
            self._cut(exc)
            return
        self.disk_full = True
        log.error(
            "capture: %s has %.1f MiB free, under the %.0f MiB kept free: %s is finished (sound); "
            "recording is paused, messages are dropped and counted until space returns",
            self.path.parent,
            free / 2**20,
            self.min_free_bytes / 2**20,
            part,
        )

    def _cut(self, exc: OSError) -> None:
        """A write failed: the part keeps what reached the disk (its last whole chunks); pause."""
        part, cut = self.parts[-1], self._writer is not None  # not cut: finished, the next one did not start
        self._writer = None
        try:
            self._file.close()
        except OSError:
            pass
        if cut:
            self.cut_parts.append(part)
        self.disk_full = True
        log.error(
            "capture: writing %s failed (%s; %.1f MiB free): the part is cut at its last whole chunk "
            "and recording is paused, messages are dropped and counted until space returns",
            part,
            exc,
            self._free() / 2**20,
        )

    def _resume_if_room(self) -> None:
        """While paused: look at the free space every 2 s; with room for a few chunks, go on."""
        now = time.monotonic()
        if now - self._space_checked_at < 2.0:
            return
        self._space_checked_at = now
        free = self._free()
        if free >= self.min_free_bytes + 8 * self.chunk_bytes:
            try:
                self._open_part()
            except OSError as exc:
                log.error("capture: cannot start the next part (%s): still paused", exc)
                return
            self.disk_full = False
            log.warning(
                "capture: %.1f MiB free again: continues in %s (%d messages dropped meanwhile)",
                free / 2**20,
                self.parts[-1],
                self.dropped_no_space,
            )

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def _channel(self, writer: Writer, key: str, data: bytes) -> int:
        channel = self._channels.get(key)
        if channel is not None:
            return channel
        kind = kind_of_key(key)
        name: str | None = KEY_SPECS[kind].message if kind and not KEY_SPECS[kind].liveliness else None
        if name is None:
            try:
                name = schema_of(data, key)[0]
            except BusDecodeError:
                name = None
        if name is None:
            schema_id, encoding = 0, "application/octet-stream"
        else:
            schema_encoding, encoding, schema_data = schema_record(name)
            if name not in self._schemas:
                self._schemas[name] = writer.register_schema(name, schema_encoding, schema_data)
            schema_id = self._schemas[name]
        metadata = {"key_kind": kind or "", "qos": repr(KEY_SPECS[kind]) if kind else ""}
        channel = writer.register_channel(key, encoding, schema_id, metadata)
        self._channels[key] = channel
        return channel

    def _write(self, key: str, data: bytes, published: int | None, arrival: int) -> None:
        writer = self._writer
        assert writer is not None
        channel = self._channel(writer, key, data)
        if published is None:
            self.untimed += 1
        seq = self._sequence.get(key, 0)  # per key, continued across parts
        self._sequence[key] = seq + 1
        writer.add_message(
            channel, log_time=arrival, data=data, publish_time=arrival if published is None else published, sequence=seq
        )
        self.written += 1
        self.written_bytes += len(data)

    def _chunk_closed(self) -> None:
        """After a chunk went to disk: start the next part when this one is big enough."""
        if self._file.tell() >= self.split_bytes:
            self._finish_part()
            self._open_part()
            log.info("capture continues in %s", self.parts[-1])

    def _run(self) -> None:
        chunk_opened: float | None = None
        while True:
            self._wake.wait(timeout=self.chunk_age_s / 4)
            self._wake.clear()
            if self._writer is None:
                self._resume_if_room()
            while True:
                with self._lock:
                    if not self._queue:
                        break
                    item = self._queue.popleft()
                    self._queued_bytes -= len(item[1])
                if self._writer is not None and not self._room_left(len(item[1])):
                    self._pause()
                    chunk_opened = None
                if self._writer is None:
                    self.dropped_no_space += 1
                    continue
                try:
                    before = self._file.tell()
                    self._write(*item)
                    if chunk_opened is None:
                        chunk_opened = time.monotonic()
                    if self._file.tell() != before:  # the writer closed a chunk by size
                        chunk_opened = None
                        self._file.flush()
                        self._chunk_closed()
                except OSError as exc:
                    self._cut(exc)
                    chunk_opened = None
            if (
                self._writer is not None
                and chunk_opened is not None
                and time.monotonic() - chunk_opened >= self.chunk_age_s
            ):
                try:
                    self._writer.flush()  # closes the open chunk early, so a crash loses little
                    self._chunk_closed()
                except OSError as exc:
                    self._cut(exc)
                chunk_opened = None
            if self._stopping.is_set():
                with self._lock:
                    if not self._queue:
                        return
