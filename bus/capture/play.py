"""`risnoma play`: publish a capture back onto Zenoh, with its original timing or as fast as it can.

Every message is put with RELIABLE + BLOCK whatever its original QoS, so a fast replay (into a
replay service, say) loses nothing. Publish times are the replay's; the bytes are the captured ones.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import zenoh

from risnoma.bus.capture.reading import Capture, topic_matches
from risnoma.bus.net.keys import PREFIX

log = logging.getLogger(__name__)


def _matched(publisher: zenoh.Publisher) -> bool:
    # zenoh 1.10's stub says `matching_status` is a bool; it is a MatchingStatus
    return bool(publisher.matching_status.matching)  # type: ignore[attr-defined]


def _retarget(topic: str, to_run: str | None) -> str:
    if not to_run:
        return topic
    parts = topic.split("/", 2)
    return "/".join((PREFIX, to_run, parts[2])) if len(parts) == 3 and parts[0] == PREFIX else topic


def play(
    session: zenoh.Session,
    path: str | Path,
    *,
    rate: float = 1.0,
    fast: bool = False,
    topics: list[str] | None = None,
    to_run: str | None = None,
    wait_s: float = 2.0,
    stop: threading.Event | None = None,
    linger_s: float = 0.5,
) -> int:
    """Publish the messages of ``path``; returns how many were put.

    Args:
        session: an open session.
        rate: speed factor on the original timing (2.0 plays twice as fast).
        fast: ignore the timing and publish as fast as possible.
        topics: only topics included by these key expressions (all if empty).
        to_run: publish under ``risnoma/<to_run>/`` instead of the captured run.
        wait_s: wait up to this long for subscribers to match every topic before starting.
        stop: set to end early.
        linger_s: pause after the last put so queued messages leave before the session closes.
    """
    if rate <= 0:
        raise ValueError(f"rate must be > 0, got {rate}")
    stop = stop or threading.Event()
    capture = Capture(path)
    publishers: dict[str, zenoh.Publisher] = {}
    for topic in capture.topics():
        if topics and not topic_matches(topic, topics):
            continue
        publishers[topic] = session.declare_publisher(
            _retarget(topic, to_run),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline and not all(_matched(p) for p in publishers.values()):
        time.sleep(0.02)
    unmatched = [t for t, p in publishers.items() if not _matched(p)]
    if unmatched:
        log.info("no subscriber yet for %d of %d topics (e.g. %s)", len(unmatched), len(publishers), unmatched[0])
    sent, start_wall, start_log = 0, time.monotonic(), None
    try:
        for rec in capture.records(topics or ()):
            if stop.is_set():
                break
            if not fast:
                start_log = rec.log_time if start_log is None else start_log
                delay = start_wall + (rec.log_time - start_log) / 1e9 / rate - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
            publishers[rec.topic].put(rec.data)
            sent += 1
    finally:
        # Closing a session drops what is still queued for the network; give the last puts time to leave.
        time.sleep(linger_s)
        for publisher in publishers.values():
            publisher.undeclare()
    if capture.truncated:
        log.warning("capture was cut short: played up to its last complete chunk")
    log.info("played %d messages from %s in %.2f s", sent, path, time.monotonic() - start_wall)
    return sent
