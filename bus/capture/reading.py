"""Read a capture back, finished or cut short (a recorder killed outright).

A finished file is read through its index; a file without a summary is read linearly with
chunk CRCs checked, up to its last complete chunk, and :attr:`Capture.truncated` says so.
"""

from __future__ import annotations

import dataclasses
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path

import zenoh
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Channel, Message, Schema


@dataclasses.dataclass
class Record:
    """One captured message with its channel's topic and schema name."""

    topic: str
    schema: str
    encoding: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


def check_patterns(patterns: Iterable[str]) -> None:
    """Raise ValueError naming the first pattern that is not a Zenoh key expression."""
    for p in patterns:
        try:
            zenoh.KeyExpr(p)
        except zenoh.ZError as exc:
            raise ValueError(f"{p!r} is not a key expression: {str(exc).split(' at ')[0]}") from None


def topic_matches(topic: str, patterns: Iterable[str]) -> bool:
    """True if ``topic`` equals or is included by one of the key expressions in ``patterns``."""
    patterns = list(patterns)
    if not patterns:
        return True
    key = zenoh.KeyExpr(topic)
    return any(p == topic or zenoh.KeyExpr(p).includes(key) for p in patterns)


class Capture:
    """An MCAP capture on disk. Iterate :meth:`records`; check :attr:`truncated` afterwards."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.truncated = False
        self.stop_reason = ""
        self.metadata: dict[str, dict[str, str]] = {}

    def _summary_ok(self) -> bool:
        with open(self.path, "rb") as f:
            try:
                summary = make_reader(f, validate_crcs=True).get_summary()
            except (McapError, struct.error, ValueError):
                return False
            return summary is not None and bool(summary.chunk_indexes)

    def records(self, topics: Iterable[str] = ()) -> Iterator[Record]:
        """Every message in file order, optionally only those whose topic matches ``topics``."""
        patterns = list(topics)
        self.truncated, self.stop_reason = False, ""
        with open(self.path, "rb") as f:
            if self._summary_ok():
                reader = make_reader(f, validate_crcs=True)
                yield from self._wrap(reader.iter_messages(log_time_order=False), patterns)
                f.seek(0)
                self.metadata = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
                return
            f.seek(0)
            try:
                yield from self._wrap(
                    NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False), patterns
                )
            except (McapError, struct.error, ValueError) as exc:
                self.truncated = True
                self.stop_reason = f"{type(exc).__name__}: {exc}".strip(": ")
            else:
                self.truncated = True
                self.stop_reason = "no summary section (recorder did not finish)"

    @staticmethod
    def _wrap(items: Iterator[tuple[Schema | None, Channel, Message]], patterns: list[str]) -> Iterator[Record]:
        matched: dict[int, bool] = {}
        for schema, channel, message in items:
            keep = matched.get(channel.id)
            if keep is None:
                keep = matched[channel.id] = topic_matches(channel.topic, patterns)
            if keep:
                yield Record(
                    channel.topic,
                    schema.name if schema else "",
                    channel.message_encoding,
                    message.log_time,
                    message.publish_time,
                    message.sequence,
                    bytes(message.data),
                )

    def topics(self) -> list[str]:
        """The topics present, in order of first appearance."""
        seen: dict[str, None] = {}
        for record in self.records():
            seen.setdefault(record.topic)
        return list(seen)
