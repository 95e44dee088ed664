"""The fleet of a run as the bus shows it: every process's liveliness token and its latest metrics,
wherever it runs. `risnoma status` prints it; `risnoma up` shows the processes it did not start
(an actor joined from another host) and counts every actor that ever joined.

    risnoma status --connect tcp/10.0.0.5:7447 --run myrun            # one table, then exit
    risnoma status --connect tcp/10.0.0.5:7447 --run myrun --watch    # refreshed every 2 s
    risnoma status --connect tcp/10.0.0.5:7447 --run myrun --json     # for scripts
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import threading
import time
from typing import Any

import zenoh

from risnoma.bus.net.keys import Keys, kind_of_key
from risnoma.bus.net.session import BusConfig

log = logging.getLogger("risnoma.fleet")
METRICS_MAX_BYTES = 64 << 10  # a metrics message is a few hundred bytes; anything far larger is refused


@dataclasses.dataclass
class Member:
    """One process of the run."""

    role: str
    ident: str
    alive: bool = False
    joined: float | None = None  # Unix time its token appeared (as seen here)
    left: float | None = None
    metrics: dict[str, Any] = dataclasses.field(default_factory=dict)
    metrics_time: float | None = None  # Unix time of its latest metrics (as seen here)

    def row(self, now: float) -> dict[str, Any]:
        return {
            "role": self.role,
            "id": self.ident,
            "alive": self.alive,
            "joined": self.joined,
            "left": self.left,
            "metrics_age_s": None if self.metrics_time is None else round(now - self.metrics_time, 1),
            "metrics": self.metrics,
        }


class Fleet:
    """Watches `alive/**` (with history: the tokens already there) and `metrics/**` of one run."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.keys = keys
        self._lock = threading.Lock()
        self._members: dict[tuple[str, str], Member] = {}
        self.rejected = 0
        self._alive = session.liveliness().declare_subscriber(keys.alive_all(), self._on_alive, history=True)
        self._metrics = session.declare_subscriber(keys.metrics_all(), self._on_metrics)

    def _member(self, role: str, ident: str) -> Member:
        return self._members.setdefault((role, ident), Member(role, ident))

    def _parts(self, key: str, kind: str) -> tuple[str, str] | None:
        if kind_of_key(key) != kind or not key.startswith(self.keys.prefix + "/"):
            return None
        parts = key.split("/")
        return parts[3], parts[4]

    def _on_alive(self, sample: zenoh.Sample) -> None:
        who = self._parts(str(sample.key_expr), "alive")
        if who is None:
            return
        with self._lock:
            m = self._member(*who)
            if sample.kind == zenoh.SampleKind.PUT:
                m.alive, m.joined, m.left = True, time.time(), None
            else:
                m.alive, m.left = False, time.time()

    def _on_metrics(self, sample: zenoh.Sample) -> None:
        from risnoma.bus.wire.control import decode_control  # torch-free: `up` and `status` never load torch
        from risnoma.bus.wire.messages import Metrics

        key = str(sample.key_expr)
        who = self._parts(key, "metrics")
        try:
            if who is None:
                raise ValueError(f"not a metrics key of run {self.keys.run}")
            msg = decode_control(sample.payload.to_bytes(), Metrics, max_bytes=METRICS_MAX_BYTES, source=key)
        except Exception as exc:  # a forged or cut message: counted, never fatal
            self.rejected += 1
            if self.rejected <= 3:
                log.warning("rejected metrics on %s: %s", key, exc)
            return
        with self._lock:  # the key says who sent it; the message's own role/id fields are not trusted
            m = self._member(*who)
            m.metrics, m.metrics_time = dict(msg.values), time.time()

    def members(self) -> list[Member]:
        """Every process seen, live or gone, by role then id."""
        with self._lock:
            return [
                dataclasses.replace(m, metrics=dict(m.metrics))
                for m in sorted(self._members.values(), key=lambda m: (m.role, _num(m.ident)))
            ]

    def ever(self, role: str) -> list[str]:
        """Ids of every process of `role` that was ever alive while watched."""
        return [m.ident for m in self.members() if m.role == role and m.joined is not None]

    def close(self) -> None:
        for entity in (self._alive, self._metrics):
            try:
                entity.undeclare()
            except Exception:  # the session may be closing already
                pass


def _num(ident: str) -> tuple[int, str]:
    return (int(ident), "") if ident.isdigit() else (1 << 30, ident)


@dataclasses.dataclass
class StatusArgs:
    """Every live process of a run on any host, from the bus (liveliness and metrics), in one table.
    Example: risnoma status --connect tcp/127.0.0.1:7447 --run up-20261215-0400 --watch"""

    bus: BusConfig = dataclasses.field(default_factory=BusConfig)
    """--connect: the run's router; --run: its name (the key prefix risnoma/<run>/; `risnoma up` prints it)"""
    watch: bool = False
    """refresh every --interval-s until Ctrl-C"""
    json: bool = False
    """print the members as JSON (one document; with --watch one per refresh, one per line)"""
    wait_s: float = 3.0
    """how long to listen before the first table (metrics arrive every 1-5 s)"""
    interval_s: float = 2.0
    """seconds between refreshes with --watch"""


def _table(members: list[Member], run: str) -> Any:
    from rich.table import Table
    from rich.text import Text

    from risnoma.deploy.view import describe  # the same few numbers per role as `up`'s live view

    now = time.time()
    table = Table(title=f"run {run}: {sum(m.alive for m in members)} live process(es)")
    for col in ("role", "id", "state", "metrics age", "what it does"):
        table.add_column(col)
    for m in members:
        state = (
            Text("alive", style="green") if m.alive else Text(f"gone {now - (m.left or now):.0f} s ago", style="dim")
        )
        age = "-" if m.metrics_time is None else f"{now - m.metrics_time:.1f} s"
        table.add_row(m.role, m.ident, state, age, describe(m.role, m.metrics))
    return table


def main(argv: list[str]) -> int:
    """Entry point of `risnoma status ...`."""
    import tyro

    from risnoma.bus.net.session import BusConnectError, open_session
    from risnoma.bus.role.process import setup_process
    from risnoma.deploy.summary import output_console

    args = tyro.cli(StatusArgs, args=argv, prog="risnoma status", config=(tyro.conf.OmitArgPrefixes,))
    run = args.bus.run
    if args.wait_s < 0 or args.interval_s <= 0:
        print("risnoma status: --wait-s must be >= 0 and --interval-s > 0", file=sys.stderr)
        return 2
    try:
        keys = Keys(run)
    except ValueError as exc:
        print(f"risnoma status: --run: {exc}", file=sys.stderr)
        return 2
    stop = setup_process("status", "0", threads=0)
    try:
        session = open_session(args.bus)
    except (BusConnectError, ValueError) as exc:
        print(f"risnoma status: {exc}", file=sys.stderr)
        return 1
    console = output_console()  # off a terminal, the table whole rather than cut at 80 columns
    fleet = Fleet(session, keys)
    try:
        stop.wait(args.wait_s)
        while True:
            members = fleet.members()
            if args.json:
                print(
                    json.dumps({"run": run, "time": time.time(), "members": [m.row(time.time()) for m in members]}),
                    flush=True,
                )
            else:
                console.print(_table(members, run))
            if not args.watch or stop.wait(args.interval_s):
                break
    finally:
        fleet.close()
        session.close()
    return 0
