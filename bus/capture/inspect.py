"""`risnoma inspect`: summarise, decode and export an MCAP capture."""

from __future__ import annotations

import csv
import dataclasses
import datetime
import json
from collections import defaultdict
from pathlib import Path
from typing import Any, TextIO, TypedDict

import numpy as np

from risnoma.bus.capture.reading import Capture
from risnoma.bus.wire.codec import BusDecodeError, decode, tensors_of
from risnoma.bus.wire.messages import JSON_TYPES, MESSAGE_TYPES, Message, Metrics, RunDims, Weights


@dataclasses.dataclass
class ChannelStats:
    """Counts of one channel."""

    topic: str
    schema: str
    count: int = 0
    bytes: int = 0
    first_ns: int = 0
    last_ns: int = 0
    invalid: int = 0
    first_error: str = ""

    def rate(self) -> float:
        """Messages per second over the channel's own span."""
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0


class Summary(TypedDict):
    """What :func:`summarise` returns (JSON-able)."""

    path: str
    file_bytes: int
    complete: bool
    stop_reason: str
    messages: int
    bytes: int
    invalid: int
    start_ns: int
    end_ns: int
    duration_s: float
    recorder: dict[str, str]
    channels: list[dict[str, Any]]  # each a ChannelStats as a dict, with its rate_hz


def summarise(path: str | Path, dims: RunDims | None = None) -> Summary:
    """Read the whole capture, validating every message; return a JSON-able summary."""
    capture = Capture(path)
    stats: dict[str, ChannelStats] = {}
    for rec in capture.records():
        st = stats.get(rec.topic)
        if st is None:
            st = stats[rec.topic] = ChannelStats(rec.topic, rec.schema, first_ns=rec.log_time)
        st.count += 1
        st.bytes += len(rec.data)
        st.first_ns, st.last_ns = min(st.first_ns, rec.log_time), max(st.last_ns, rec.log_time)
        try:
            decode(rec.data, expected=MESSAGE_TYPES.get(rec.schema), dims=dims, source=rec.topic)
        except BusDecodeError as exc:
            st.invalid += 1
            st.first_error = st.first_error or str(exc)
    first = min((s.first_ns for s in stats.values()), default=0)
    last = max((s.last_ns for s in stats.values()), default=0)
    return {
        "path": str(path),
        "file_bytes": Path(path).stat().st_size,
        "complete": not capture.truncated,
        "stop_reason": capture.stop_reason,
        "messages": sum(s.count for s in stats.values()),
        "bytes": sum(s.bytes for s in stats.values()),
        "invalid": sum(s.invalid for s in stats.values()),
        "start_ns": first,
        "end_ns": last,
        "duration_s": (last - first) / 1e9,
        "recorder": capture.metadata.get("recorder", {}),
        "channels": [dict(dataclasses.asdict(s), rate_hz=round(s.rate(), 3)) for s in stats.values()],
    }


def _when(ns: int) -> str:
    return datetime.datetime.fromtimestamp(ns / 1e9, datetime.UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n} B"


def format_summary(s: Summary) -> str:
    """The summary as text a person reads at a glance."""
    state = "complete" if s["complete"] else f"CUT SHORT, read up to its last complete chunk ({s['stop_reason']})"
    lines = [
        f"{s['path']}: {_size(s['file_bytes'])} on disk, {state}",
        f"{s['messages']} messages, {_size(s['bytes'])}, {len(s['channels'])} channels, "
        f"{s['duration_s']:.2f} s"
        + (f" ({_when(s['start_ns'])} .. {_when(s['end_ns'])} UTC)" if s["messages"] else ""),
        f"invalid: {s['invalid']}" + (f"   recorder: {s['recorder']}" if s["recorder"] else ""),
        "",
    ]
    chans = s["channels"]
    width = max([len(c["topic"]) for c in chans] + [7])
    lines.append(f"{'channel':<{width}}  {'schema':<24} {'count':>8} {'bytes':>10} {'rate/s':>9} {'invalid':>7}")
    for c in chans:
        lines.append(
            f"{c['topic']:<{width}}  {c['schema'] or '-':<24} {c['count']:>8} {_size(c['bytes']):>10} "
            f"{c['rate_hz']:>9.2f} {c['invalid']:>7}"
        )
    lines += [
        f"  {c['first_error']}" if c["first_error"].startswith(c["topic"]) else f"  {c['topic']}: {c['first_error']}"
        for c in chans
        if c["first_error"]
    ]  # a decode error names its key already
    return "\n".join(lines)


def describe(msg: Message) -> str:
    """Tensor names, shapes, dtypes and min/mean/max; JSON messages pretty-printed."""
    if isinstance(msg, JSON_TYPES):
        return json.dumps({"schema": msg.SCHEMA, **dataclasses.asdict(msg)}, indent=2)
    scalars = {
        f.name: getattr(msg, f.name) for f in dataclasses.fields(msg) if isinstance(getattr(msg, f.name), (str, int))
    }
    lines = [f"{msg.SCHEMA} {scalars}"]
    for name, t in tensors_of(msg).items():
        stats = ""
        if t.numel():
            f = t.double()
            stats = f"min {f.min().item():.4g}  mean {f.mean().item():.4g}  max {f.max().item():.4g}"
        lines.append(f"  {name:<24} {str(t.dtype).removeprefix('torch.'):<8} {str(list(t.shape)):<14} {stats}")
    return "\n".join(lines)


def show(path: str | Path, topic: str, n: int) -> str:
    """Decode and describe the first ``n`` messages whose topic matches ``topic``."""
    out = []
    for i, rec in enumerate(Capture(path).records([topic])):
        if i >= n:
            break
        head = f"--- {rec.topic} #{rec.sequence} log {_when(rec.log_time)} publish {_when(rec.publish_time)}"
        try:
            out.append(head + "\n" + describe(decode(rec.data, source=rec.topic)))
        except BusDecodeError as exc:
            out.append(head + f"\n  INVALID: {exc}")
    return "\n".join(out) if out else f"no messages on {topic}"


def _safe(topic: str) -> str:
    return topic.replace("/", "__")


def export(path: str | Path, out_dir: str | Path) -> list[Path]:
    """Metrics to CSV, every JSON message to JSON lines, tensors to ``.npz``; returns the files."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, list[dict[str, object]]] = defaultdict(list)
    arrays: dict[str, dict[str, list[np.ndarray]]] = defaultdict(lambda: defaultdict(list))
    written: list[Path] = []
    jsonl: dict[str, TextIO] = {}
    for i, rec in enumerate(Capture(path).records()):
        try:
            msg = decode(rec.data, source=rec.topic)
        except BusDecodeError:
            continue
        if isinstance(msg, JSON_TYPES):
            if rec.topic not in jsonl:
                jsonl[rec.topic] = open(out / f"{_safe(rec.topic)}.jsonl", "w")
                written.append(out / f"{_safe(rec.topic)}.jsonl")
            jsonl[rec.topic].write(rec.data.decode() + "\n")
            if isinstance(msg, Metrics):
                rows[rec.topic].append(
                    {
                        "log_time_ns": rec.log_time,
                        "publish_time_ns": rec.publish_time,
                        "time": msg.time,
                        "role": msg.role,
                        "ident": msg.ident,
                        **msg.values,
                    }
                )
        elif isinstance(msg, Weights):
            file = out / f"{_safe(rec.topic)}__v{msg.version}.npz"
            np.savez(file, allow_pickle=False, **{k: t.numpy() for k, t in msg.state.items()})
            written.append(file)
        else:
            group = arrays[rec.topic]
            tensors = tensors_of(msg)
            for name, t in tensors.items():
                group[name].append(t.numpy())
            batch = next(iter(tensors.values())).shape[0]
            group["message"].append(np.full(batch, i, dtype=np.int64))
            group["log_time_ns"].append(np.full(batch, rec.log_time, dtype=np.int64))
    for handle in jsonl.values():
        handle.close()
    for topic, table in rows.items():
        file = out / f"{_safe(topic)}.csv"
        columns = list(dict.fromkeys(k for row in table for k in row))
        with open(file, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=columns)
            writer.writeheader()
            writer.writerows(table)
        written.append(file)
    for topic, group in arrays.items():
        file = out / f"{_safe(topic)}.npz"
        np.savez(file, allow_pickle=False, **{k: np.concatenate(v) for k, v in group.items()})
        written.append(file)
    return written
