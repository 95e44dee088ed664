"""What `risnoma up` knows at one moment, as plain data: the live view draws it and the summary is
built from it, so both read in one direction (up -> snapshot -> view / summary) and neither
reaches into `Up` or the supervisor."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class ChildState:
    """One child process of the run."""

    name: str
    role: str
    ident: str
    pid: int | None
    alive: bool
    returncode: int | None
    restart_in_s: float | None  # waiting for its restart after a crash
    restarts: int
    crashes: tuple[str, ...]  # why each unasked exit happened
    log_path: Path
    stop: dict | None  # how it stopped ({"exit", "clean", "why"}), once stopped
    docs: tuple[dict, ...]  # its status files, oldest incarnation first
    node: str = ""  # where it runs when placed elsewhere (--ray); "" here

    @property
    def counters(self) -> dict[str, Any]:
        """The newest status file's counters (empty before the first)."""
        return self.docs[-1].get("counters", {}) if self.docs else {}


@dataclass(frozen=True)
class Guest:
    """A process of the run that `up` did not start (an actor joined from another host), as the bus
    shows it (deploy.fleet): its liveliness and latest metrics."""

    role: str
    ident: str
    alive: bool
    metrics: dict[str, Any]


@dataclass(frozen=True)
class RunSnapshot:
    """The run: its children, what happened, the budget's window."""

    run: str
    out: Path
    capture: Path | None
    budget: str  # "150 updates", "3 min"
    elapsed_s: float
    children: tuple[ChildState, ...]
    events: tuple[str, ...]
    problems: tuple[str, ...]
    budget_s: float = 0.0
    at_budget_start: dict[str, int] = field(default_factory=dict)
    at_budget_end: dict[str, int] = field(default_factory=dict)
    replay_queue_max: int = 0
    backlog_at_stop: int = 0
    guests: tuple[Guest, ...] = ()
    joined: dict[str, tuple[str, ...]] = field(default_factory=dict)  # role -> every id ever alive on the bus
    pss_mb: dict[str, float] = field(default_factory=dict)  # child name -> peak PSS seen (local children)
    startup_s: float = 0.0  # from `up`'s start until every actor was producing (0: it never was)

    def by_role(self, role: str) -> list[ChildState]:
        return [c for c in self.children if c.role == role]

    def child(self, name: str) -> ChildState | None:
        return next((c for c in self.children if c.name == name), None)
