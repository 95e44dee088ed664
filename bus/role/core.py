"""The skeleton every role shares: its declarations wired through the key table, its liveliness
token, status file and metrics, periodic timers, the counting of rejected messages, and the
ordered shutdown. A role writes only what it does.

    with Role("replay", args.id, session, keys, args.status_file) as role:
        role.subscriber("transitions", keys.transitions_all(), on_sample)
        role.alive()                                   # ready: others may now send to it
        metrics = Every(1.0)
        while not stop.is_set():
            ...
            if metrics.due():
                role.publish_metrics(counters)
        role.write_status(counters, final=True)
    # leaving: liveliness token first, then every subscriber, publisher and queryable (in reverse)

`Role.publisher` / `subscriber` / `queryable` / `get` refuse (`WiringError`, at start) a key the
key table (`bus.net.keys.KEY_TABLE`) does not give that role, so the table is the wiring, not a comment.
"""

from __future__ import annotations

import logging
import queue
import time
from collections import Counter
from pathlib import Path
from typing import Any

import zenoh

from risnoma.bus.net.keys import KEY_SPECS, KEY_TABLE, Keys, qos
from risnoma.bus.net.session import declare_alive
from risnoma.bus.role.options import MetricsPublisher, StatusFile

log = logging.getLogger(__name__)


class WiringError(RuntimeError):
    """A role declared a key that the key table does not give it."""


def may_publish(role: str, kind: str) -> bool:
    """Whether the key table lets `role` put on (or answer queries for) keys of `kind`."""
    spec = KEY_SPECS[kind]
    return role in spec.publishers or "*" in spec.publishers


def may_subscribe(role: str, kind: str) -> bool:
    """Whether the key table lets `role` subscribe to (or query) keys of `kind`."""
    spec = KEY_SPECS[kind]
    return role in spec.subscribers or "*" in spec.subscribers


class Every:
    """A periodic timer polled from a loop: `due()` is True once per `interval_s` (never when the
    interval is 0 or less)."""

    def __init__(self, interval_s: float, now: float | None = None) -> None:
        self.interval_s = float(interval_s)
        self.last = time.monotonic() if now is None else now

    def due(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        if self.interval_s <= 0 or now - self.last < self.interval_s:
            return False
        self.last = now
        return True


class Rejects:
    """Counts rejected messages (by what they were and by the key they came on) and logs the
    first few, then at most one line every `every_s` seconds with how many went unlogged."""

    def __init__(self, logger: logging.Logger, loud: int = 3, every_s: float = 5.0) -> None:
        self.log, self.loud, self.every_s = logger, loud, every_s
        self.by_what: Counter[str] = Counter()
        self.by_source: Counter[str] = Counter()
        self.total = 0
        self._last, self._quiet = 0.0, 0

    def __call__(self, what: str, source: str, exc: Exception) -> None:
        self.total += 1
        self.by_what[what] += 1
        self.by_source[source] += 1
        now = time.monotonic()
        if self.total <= self.loud or now - self._last >= self.every_s:
            extra = f" ({self._quiet} more not logged)" if self._quiet else ""
            self.log.warning("rejected %s #%d: %s%s", what, self.total, exc, extra)
            self._last, self._quiet = now, 0
        else:
            self._quiet += 1


class Inbox(queue.Queue):
    """What Zenoh callbacks hand to a role's main thread (`put` from any thread, `get` in the loop).

    A `queue.Queue`, on purpose not a `queue.SimpleQueue`: in CPython 3.11 a signal handler that
    runs during `SimpleQueue.get(timeout=t)` and returns after the deadline leaves the remaining
    timeout negative, which the lock takes as "wait forever" (threading's locks check for it;
    `_queue` does not). The replay's loop then blocked in `get` after its SIGTERM until its stop
    deadline killed it, whenever nothing more arrived: the stop that sometimes failed
    (tests/test_bus_role.py reproduces it).

    With `max_bytes` > 0 it is bounded by the bytes it holds (`size(item)` each; an item is taken
    while less than max_bytes are queued): `offer` then drops what does not fit and counts it
    (`dropped`, by `kind(item)`). It never blocks the Zenoh callback thread: a blocked receive path
    stalls the router's queues towards this process and, past Zenoh's wait, the links of whoever
    sends to it (a flood against the replay cut a fuzzing client off; actors would be next).
    Senders that must not lose anything re-send what was not acknowledged (the actors do).
    `qsize()` is then in bytes; `len()` counts items.
    """

    def __init__(self, max_bytes: int = 0, size: Any = None, kind: Any = None) -> None:
        self._size = size or (lambda item: 1)
        self._kind = kind or (lambda item: "message")
        self.dropped: Counter[str] = Counter()  # offers that found the inbox full, by kind
        super().__init__(maxsize=max_bytes)

    def _init(self, maxsize: int) -> None:
        super()._init(maxsize)
        self.bytes = 0

    def _qsize(self) -> int:
        return self.bytes if self.maxsize > 0 else len(self.queue)

    def _put(self, item: Any) -> None:
        self.queue.append(item)
        self.bytes += max(1, int(self._size(item)))

    def _get(self) -> Any:
        item = self.queue.popleft()
        self.bytes -= max(1, int(self._size(item)))
        return item

    def __len__(self) -> int:
        with self.mutex:
            return len(self.queue)

    def offer(self, item: Any) -> bool:
        """Put `item` if it fits; otherwise drop it, count it (`dropped`) and return False."""
        try:
            self.put_nowait(item)
            return True
        except queue.Full:
            self.dropped[self._kind(item)] += 1
            return False


class Role:
    """One role process's presence on the bus (see the module docstring)."""

    def __init__(
        self,
        name: str,
        ident: str,
        session: zenoh.Session,
        keys: Keys,
        status_file: Path | None = None,
        metrics: bool = True,
    ) -> None:
        self.name, self.ident, self.session, self.keys = name, ident, session, keys
        self.status = StatusFile(status_file, name, ident)
        self._declared: list[Any] = []
        self._token: zenoh.LivelinessToken | None = None
        self._metrics = MetricsPublisher(session, keys, name, ident) if metrics else None

    # ---- declarations, checked against the key table ------------------------------------
    def _check(self, allowed: bool, what: str, kind: str, key: str) -> None:
        if kind not in KEY_SPECS:
            raise WiringError(f"{self.name}: unknown key kind {kind!r}")
        if not allowed:
            raise WiringError(
                f"{self.name} may not {what} {key} ({kind}): bus/net/keys.py's table does not give it to {self.name}"
            )
        if self.keys.kind_of(key) != kind:
            raise WiringError(f"{self.name}: {key} is not a {kind} key")

    def _keep(self, entity: Any) -> Any:
        self._declared.append(entity)
        return entity

    def publisher(self, kind: str, key: str) -> zenoh.Publisher:
        """A publisher on `key` with the table's QoS for `kind`."""
        self._check(may_publish(self.name, kind), "publish on", kind, key)
        return self._keep(self.session.declare_publisher(key, **qos(kind)))

    def subscriber(self, kind: str, key: str, handler: Any) -> zenoh.Subscriber:
        """A subscriber on `key` (a callback or a Zenoh handler channel)."""
        self._check(may_subscribe(self.name, kind), "subscribe to", kind, key)
        return self._keep(self.session.declare_subscriber(key, handler))

    def queryable(self, kind: str, key: str, handler: Any = None) -> zenoh.Queryable:
        """A queryable answering for `key` (latest values for late joiners: the publisher's side)."""
        self._check(may_publish(self.name, kind), "answer queries for", kind, key)
        if handler is None:
            return self._keep(self.session.declare_queryable(key))
        return self._keep(self.session.declare_queryable(key, handler))

    def get(self, kind: str, key: str, timeout: float) -> Any:
        """Query `key` (the subscriber's side of a queryable)."""
        self._check(may_subscribe(self.name, kind), "query", kind, key)
        return self.session.get(key, timeout=timeout)

    def fetch(self, kind: str, key: str, timeout: float, take: Any) -> None:
        """Query `key` and hand each good reply's bytes to `take(payload, source)`; error replies
        are logged (a late joiner fetching the latest weights or endpoints)."""
        for reply in self.get(kind, key, timeout):
            if reply.ok is not None:
                take(reply.ok.payload.to_bytes(), f"get {key}")
            else:
                log.warning("get %s: error reply: %s", key, reply.err.payload.to_string()[:200])

    def watch_alive(self, role: str, handler: Any) -> Any:
        """A liveliness subscriber on every process of `role` (tokens appear and disappear)."""
        key = self.keys.alive_role(role)
        self._check(may_subscribe(self.name, "alive"), "watch", "alive", key)
        return self._keep(self.session.liveliness().declare_subscriber(key, handler))

    def subscribe_everything(self, handler: Any) -> zenoh.Subscriber:
        """One subscriber on every key of the run (the recorder's): the table must list this role
        as a subscriber of every kind."""
        missing = [spec.kind for spec in KEY_TABLE if not may_subscribe(self.name, spec.kind)]
        if missing:
            raise WiringError(f"{self.name} may not subscribe to everything: not a subscriber of {missing}")
        return self._keep(self.session.declare_subscriber(self.keys.everything(), handler))

    def undeclare(self, entity: Any) -> None:
        """Undeclare one declaration now (a role that must stop receiving before its last work)."""
        if entity in self._declared:
            self._declared.remove(entity)
            entity.undeclare()

    def alive(self) -> None:
        """Declare the liveliness token: the role is ready (`up` and other roles wait for it)."""
        if self._token is None:
            self._token = declare_alive(self.session, self.keys, self.name, self.ident)

    # ---- what it reports ------------------------------------------------------------------
    def write_status(self, counters: dict[str, Any], final: bool = False, force: bool = False) -> None:
        self.status.write(counters, final=final, force=force)

    def publish_metrics(self, values: dict[str, Any]) -> None:
        if self._metrics is not None:
            self._metrics.publish(values)

    # ---- leaving, in order ------------------------------------------------------------------
    def close(self) -> None:
        """Withdraw the liveliness token, then undeclare everything, newest first."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        while self._declared:
            self._declared.pop().undeclare()
        if self._metrics is not None:
            self._metrics.close()
            self._metrics = None

    def __enter__(self) -> Role:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["Role", "Inbox", "Every", "Rejects", "WiringError", "may_publish", "may_subscribe"]
