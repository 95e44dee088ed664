"""The live view of `risnoma up`: one table of every process, refreshed twice a second.

On a terminal it is a rich `Live` table; elsewhere (logs, CI) a one-line digest every 10 s.
"""
from __future__ import annotations

import contextlib
import time
from typing import TYPE_CHECKING, Any, Iterator

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

if TYPE_CHECKING:
    from deploy.up import Up


def _fmt(value: Any, spec: str = "") -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return format(value, spec or ".2f")
    return str(value)


def describe(role: str, c: dict[str, Any]) -> str:
    """The few numbers that matter for one role, from its status counters."""
    if role == "actor":
        return (f"{_fmt(c.get('steps_per_s'), '.0f')} steps/s  sent {_fmt(c.get('sent_transitions'))}  "
                f"weights v{_fmt(c.get('weights_version'))}  sum-rate {_fmt(c.get('recent_sum_rate'))}  "
                f"eps {_fmt(c.get('epsilon'), '.3f')}  endpoints {_fmt(c.get('endpoints_source'))}")
    if role == "replay":
        return (f"size {_fmt(c.get('size'))}  in {_fmt(c.get('inserts_per_s'), '.0f')}/s  "
                f"out {_fmt(c.get('samples_per_s'), '.0f')}/s  ratio {_fmt(c.get('ratio'))}  "
                f"rejected {_fmt(c.get('rejected'))}")
    if role == "learner":
        return (f"updates {_fmt(c.get('updates'))}  {_fmt(c.get('updates_per_s'), '.1f')}/s  "
                f"loss {_fmt(c.get('loss'), '.4f')}  weights v{_fmt(c.get('weights_version'))}  "
                f"eval sum-rate {_fmt(c.get('eval_sum_rate'))}")
    return ""


class LiveView:
    """Renders the state of an `Up` run."""

    def __init__(self, up: Up, enabled: bool = True) -> None:
        self.up = up
        self.console = Console()
        self.enabled = enabled
        self._live: Live | None = None
        self._last_line = 0.0
        self._events_shown = 0

    def crashed(self) -> list[Text]:
        """One red line per role that crashed: how often, why the last time, where its log is."""
        lines = []
        for child in self.up.sup.children:
            if child.crashes:
                lines.append(Text(f"RESTARTED {child.name} x{len(child.crashes)}: last {child.crashes[-1]}; "
                                  f"log {child.log_path}", style="bold red"))
        return lines

    def table(self) -> Group:
        up = self.up
        elapsed = time.monotonic() - up.started
        budget = f"{up.cfg.updates} updates" if up.cfg.updates else f"{up.cfg.minutes:g} min"
        table = Table(title=f"risnoma up: run {up.run}  ({elapsed:.0f} s, budget {budget})", expand=True)
        for col, just in (("process", "left"), ("state", "left"), ("restarts", "right"), ("what it does", "left")):
            table.add_column(col, justify=just)  # type: ignore[arg-type]
        statuses = up.statuses()
        for child in up.sup.children:
            if child.alive():
                state = Text(f"running (pid {child.proc.pid})", style="green")  # type: ignore[union-attr]
            elif child.restart_at is not None:
                state = Text(f"restarting in {max(0.0, child.restart_at - time.monotonic()):.0f} s", style="yellow")
            else:
                code = child.proc.returncode if child.proc else None
                state = Text(f"exited ({code})", style="red" if code else "dim")
            docs = statuses.get(child.name) or []
            counters = docs[-1]["counters"] if docs else {}
            table.add_row(child.name, state, str(child.restarts), describe(child.role, counters))
        events = up.sup.events[-4:]
        return Group(*self.crashed(), table, *(Text(e, style="yellow") for e in events))

    def refresh(self) -> None:
        if not self.enabled:
            return
        if self._live is not None:
            self._live.update(self.table())
            return
        for event in self.up.sup.events[self._events_shown:]:  # at once, not at the next tick
            self.console.print(f"[{time.monotonic() - self.up.started:5.0f} s] {event}", style="bold red",
                               highlight=False)
        self._events_shown = len(self.up.sup.events)
        if time.monotonic() - self._last_line >= 10:
            self._last_line = time.monotonic()
            st = self.up.statuses()
            parts = []
            for name, docs in st.items():
                if docs and name.split("-")[0] in ("actor", "replay", "learner"):
                    parts.append(f"{name}: {describe(name.split('-')[0], docs[-1]['counters'])}")
            self.console.print(f"[{time.monotonic() - self.up.started:5.0f} s] " + " | ".join(parts))

    @contextlib.contextmanager
    def starting(self) -> Iterator[None]:
        with self.console.status("starting router, replay, learner, predictor and actors"):
            yield

    @contextlib.contextmanager
    def live(self) -> Iterator[None]:
        if self.enabled and self.console.is_terminal:
            with Live(self.table(), console=self.console, refresh_per_second=2) as live:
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
