"""What every role process shares: its common flags, the system config file, its status file.

A role's CLI dataclass has the fields of `RoleOptions` (flat flags: `--config`, `--id`,
`--threads`, `--status-file`, `--connect`, `--run`, ...) plus one nested dataclass of its own
settings. `parse_role_args` reads the system TOML named by `--config` first (its `[bus]` table
and the role's own table, e.g. `[replay]`), then lets flags override it:

    defaults  <  the TOML file  <  command-line flags

`StatusFile` is how a role leaves its counters for `risnoma up` and for people: a small JSON file
rewritten atomically (write + rename), so a reader never sees half a file, even after SIGKILL.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
import tomllib
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import tyro

from risnoma.bus.net.session import BusConfig

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")  # the configuration dataclasses


class ConfigFileError(ValueError):
    """The system configuration file is unreadable or names an unknown field."""


@dataclasses.dataclass
class RoleOptions:
    """Flags every role takes (a role's Args dataclass inherits them)."""

    config: Path | None = None
    """System configuration TOML (e.g. deploy/local.toml): [bus], [room] and the role's own table."""
    id: str = "0"
    """This process's id within its role (actor 0, 1, ...)."""
    threads: int = 1
    """torch threads for this process (every process of a machine shares its cores: 1 unless it has them to itself)."""
    status_file: Path | None = None
    """Where to keep this process's counters as JSON (rewritten atomically, read by `risnoma up`)."""
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)


def read_toml(path: Path | None) -> dict[str, Any]:
    """The system configuration file as a dict ({} without one); errors name the file."""
    if path is None:
        return {}
    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigFileError(f"{path}: no such configuration file") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigFileError(f"{path}: {exc}") from None


def from_table(cls: type[T], table: dict[str, Any], where: str) -> T:
    """Build dataclass `cls` from a TOML table; unknown keys are an error naming them and `where`."""
    from_dict = getattr(cls, "from_dict", None)  # a class that reads its own table (RoomConfig)
    if from_dict is not None:
        return from_dict(table)
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise ConfigFileError(f"[{where}]: unknown field(s) {', '.join(unknown)}; known: {', '.join(names)}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in table.items():
        kind = hints.get(key)
        if isinstance(kind, type) and dataclasses.is_dataclass(kind) and isinstance(value, dict):
            value = from_table(kind, value, f"{where}.{key}")
        elif isinstance(value, list) and typing.get_origin(kind) is tuple:
            value = tuple(value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigFileError(f"[{where}]: {exc}") from None


def _config_path(argv: list[str]) -> Path | None:
    for i, arg in enumerate(argv):
        if arg == "--config" and i + 1 < len(argv):
            return Path(argv[i + 1])
        if arg.startswith("--config="):
            return Path(arg.split("=", 1)[1])
    return None


def parse_role_args(cls: type[T], argv: list[str], prog: str, section: str | tuple[str, ...]) -> T:
    """Parse a role's flags over the defaults its `--config` file gives.

    Args:
        cls: the role's Args dataclass (a RoleOptions subclass).
        section: the role's table(s) in the file (`[actor]`, `[replay]`, ...), each filling the
            field of `cls` of the same name; `[bus]` fills `bus`.
    Exits with status 2 and a one-line message when the file is bad.
    """
    path = _config_path(argv)
    try:
        data = read_toml(path)
        changes: dict[str, Any] = {}
        fields = {f.name for f in dataclasses.fields(cls)}
        hints = typing.get_type_hints(cls)
        sections = (section,) if isinstance(section, str) else tuple(section)
        for name in ("bus", *sections):
            if name in data and name in fields:
                changes[name] = from_table(hints[name], data[name], name)
        default = cls(**changes)
    except (ConfigFileError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    return tyro.cli(cls, args=argv, prog=prog, default=default, config=(tyro.conf.OmitArgPrefixes,))


def room_table(path: Path | None) -> dict[str, Any]:
    """The `[room]` table of the system configuration file ({} when absent)."""
    return read_toml(path).get("room", {})


class StatusFile:
    """A role's counters as JSON, rewritten atomically; `None` path makes it a no-op."""

    def __init__(self, path: Path | None, role: str, ident: str, min_interval_s: float = 0.5) -> None:
        self.path = Path(path) if path else None
        self.role, self.ident = role, ident
        self.min_interval_s = min_interval_s
        self._last = 0.0
        self.started = time.time()

    def write(self, counters: dict[str, Any], final: bool = False, force: bool = False) -> None:
        """Write `counters` (at most every min_interval_s unless `final` or `force`)."""
        if self.path is None:
            return
        now = time.monotonic()
        if not (final or force) and now - self._last < self.min_interval_s:
            return
        self._last = now
        doc = {
            "role": self.role,
            "id": self.ident,
            "pid": os.getpid(),
            "started": self.started,
            "time": time.time(),
            "final": final,
            "counters": counters,
        }
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(doc, indent=1, sort_keys=True))
        os.replace(tmp, self.path)


def read_status(path: Path) -> dict[str, Any] | None:
    """A status file's contents, or None if it does not exist (yet)."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        return None


__all__ = [
    "RoleOptions",
    "ConfigFileError",
    "parse_role_args",
    "read_toml",
    "from_table",
    "room_table",
    "StatusFile",
    "read_status",
]


class MetricsPublisher:
    """Puts a role's `Metrics` on `metrics/<role>/<id>` (best effort; never raises on NaN)."""

    def __init__(self, session, keys, role: str, ident: str) -> None:
        from risnoma.bus.net.keys import qos

        self.publisher = session.declare_publisher(keys.metrics(role, ident), **qos("metrics"))
        self.role, self.ident = role, ident

    def publish(self, values: dict[str, Any]) -> None:
        import math

        from risnoma.bus.wire.control import encode_control
        from risnoma.bus.wire.messages import Metrics

        # JSON has no NaN or inf: such values are left out, as None ones are
        clean = {
            k: v for k, v in values.items() if v is not None and not (isinstance(v, float) and not math.isfinite(v))
        }
        self.publisher.put(encode_control(Metrics(self.role, self.ident, time.time(), clean)))

    def close(self) -> None:
        self.publisher.undeclare()
