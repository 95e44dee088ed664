"""The live view of `risnoma up`: one table of every process, refreshed twice a second.

On a terminal it is a rich `Live` table; elsewhere (logs, CI) a one-line digest every 10 s.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from typing import Any

from rich.console import Console, Group, JustifyMethod
from rich.live import Live
from rich.table import Table
from rich.text import Text

from risnoma.deploy.snapshot import RunSnapshot


def _fmt(value: Any, spec: str = "") -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return format(value, spec or ".2f")
    return str(value)


def describe(role: str, c: dict[str, Any]) -> str:
    """The few numbers that matter for one role, from its status counters."""
    if role == "actor":
        return (
            f"{_fmt(c.get('steps_per_s'), '.0f')} steps/s  sent {_fmt(c.get('sent_transitions'))}  "
            f"weights v{_fmt(c.get('weights_version'))}  sum-rate {_fmt(c.get('recent_sum_rate'))}  "
            f"eps {_fmt(c.get('epsilon'), '.3f')}  endpoints {_fmt(c.get('endpoints_source'))}"
        )
    if role == "replay":
        return (
            f"size {_fmt(c.get('size'))}  in {_fmt(c.get('inserts_per_s'), '.0f')}/s  "
            f"out {_fmt(c.get('samples_per_s'), '.0f')}/s  ratio {_fmt(c.get('ratio'))}  "
            f"rejected {_fmt(c.get('rejected'))}"
            + (f"  LOG CANNOT WRITE: {c['disk_error']}" if c.get("disk_error") else "")
        )
    if role == "learner":
        return (
            f"updates {_fmt(c.get('updates'))}  {_fmt(c.get('updates_per_s'), '.1f')}/s  "
            f"loss {_fmt(c.get('loss'), '.4f')}  weights v{_fmt(c.get('weights_version'))}  "
            f"eval sum-rate {_fmt(c.get('eval_sum_rate'))}"
        )
    return ""


def compact_line(snap: RunSnapshot) -> str:
    """One short line of the whole run, for logs and CI (the table is for terminals)."""
    learner = next((c.counters for c in snap.children if c.role == "learner"), {})
    replay = next((c.counters for c in snap.children if c.role == "replay"), {})
    actors = [c.counters for c in snap.children if c.role == "actor"]
    actors += [g.metrics for g in snap.guests if g.role == "actor" and g.alive]
    steps = "+".join(_fmt(a.get("steps_per_s"), ".0f") for a in actors)
    sent = sum(a.get("sent_transitions", 0) for a in actors)
    restarts = sum(c.restarts for c in snap.children)
    return (
        f"[{snap.elapsed_s:5.0f} s] learner {_fmt(learner.get('updates'))} updates "
        f"({_fmt(learner.get('updates_per_s'), '.0f')}/s) eval {_fmt(learner.get('eval_sum_rate'), '.1f')} | "
        f"replay {_fmt(replay.get('size'))} in {_fmt(replay.get('inserts_per_s'), '.0f')}/s "
        f"out {_fmt(replay.get('samples_per_s'), '.0f')}/s | actors {steps} steps/s, sent {sent}"
        + (f" | RESTARTS {restarts}" if restarts else "")
    )


class LiveView:
    """Renders snapshots of an `up` run (`snapshot()` returns the current one)."""

    def __init__(self, snapshot: Callable[[], RunSnapshot], enabled: bool = True) -> None:
        self.snapshot = snapshot
        self.console = Console()
        self.enabled = enabled
        self._live: Live | None = None
        self._last_line = 0.0
        self._events_shown = 0

    @staticmethod
    def crashed(snap: RunSnapshot) -> list[Text]:
        """One red line per role that crashed: how often, why the last time, where its log is."""
        return [
            Text(f"RESTARTED {c.name} x{len(c.crashes)}: last {c.crashes[-1]}; log {c.log_path}", style="bold red")
            for c in snap.children
            if c.crashes
        ]

    def table(self, snap: RunSnapshot) -> Group:
        table = Table(title=f"risnoma up: run {snap.run}  ({snap.elapsed_s:.0f} s, budget {snap.budget})", expand=True)
        columns: tuple[tuple[str, JustifyMethod], ...] = (
            ("process", "left"),
            ("state", "left"),
            ("restarts", "right"),
            ("what it does", "left"),
        )
        for col, just in columns:
            table.add_column(col, justify=just)
        for child in snap.children:
            if child.alive:
                state = Text(f"running (pid {child.pid})", style="green")
            elif child.restart_in_s is not None:
                state = Text(f"restarting in {child.restart_in_s:.0f} s", style="yellow")
            else:
                state = Text(f"exited ({child.returncode})", style="red" if child.returncode else "dim")
            table.add_row(child.name, state, str(child.restarts), describe(child.role, child.counters))
        for guest in snap.guests:  # started elsewhere: what the bus says of it
            state = Text("alive (joined)", style="green") if guest.alive else Text("left", style="dim")
            table.add_row(f"{guest.role}-{guest.ident}", state, "-", describe(guest.role, guest.metrics))
        return Group(*self.crashed(snap), table, *(Text(e, style="yellow") for e in snap.events[-4:]))

    def refresh(self) -> None:
        if not self.enabled:
            return
        snap = self.snapshot()
        if self._live is not None:
            self._live.update(self.table(snap))
            return
        for event in snap.events[self._events_shown :]:  # at once, not at the next tick
            self.console.print(f"[{snap.elapsed_s:5.0f} s] {event}", style="bold red", highlight=False)
        self._events_shown = len(snap.events)
        if time.monotonic() - self._last_line >= 10:
            self._last_line = time.monotonic()
            self.console.print(compact_line(snap), soft_wrap=True, highlight=False)

    @contextlib.contextmanager
    def starting(self) -> Iterator[None]:
        with self.console.status("starting router, replay, learner, predictor and actors"):
            yield

    @contextlib.contextmanager
    def live(self) -> Iterator[None]:
        if self.enabled and self.console.is_terminal:
            with Live(self.table(self.snapshot()), console=self.console, refresh_per_second=2) as live:
                self._live = live
                try:
                    yield
                finally:
                    self._live = None
        else:
            yield

    @contextlib.contextmanager
    def stopping(self) -> Iterator[None]:
        with self.console.status("stopping: actors, then (once the replay has everything) learner, replay"):
            yield
