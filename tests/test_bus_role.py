"""The role skeleton and the key table as wiring: declarations the table does not give a role are
refused at start, `up`'s start and stop order comes from the table, timers and reject counting."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import pytest
import zenoh

from risnoma.bus.net.keys import KEY_TABLE, Keys, start_order, waited_for
from risnoma.bus.role.core import Every, Rejects, Role, WiringError
from risnoma.bus.testing import plain_zenoh_config
from risnoma.deploy.snapshot import ChildState, RunSnapshot
from risnoma.deploy.summary import build_summary
from risnoma.deploy.view import LiveView

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker

KEYS = Keys("wiring")


@pytest.fixture
def session():
    with zenoh.open(plain_zenoh_config()) as s:
        yield s


def test_a_role_may_declare_only_what_the_table_gives_it(session, tmp_path: Path) -> None:
    with Role("actor", "0", session, KEYS, tmp_path / "status.json") as actor:
        actor.publisher("transitions", KEYS.transitions("0"))
        actor.subscriber("weights", KEYS.weights(), zenoh.handlers.RingChannel(1))
        with pytest.raises(WiringError, match="actor may not publish on .*weights.*does not give it to actor"):
            actor.publisher("weights", KEYS.weights())  # a forged policy from an actor: refused at start
        with pytest.raises(WiringError, match="may not subscribe to"):
            actor.subscriber("batches", KEYS.batches("l0"), zenoh.handlers.RingChannel(1))
        with pytest.raises(WiringError, match="is not a transitions key"):
            actor.publisher("transitions", KEYS.weights())
        with pytest.raises(WiringError, match="may not subscribe to everything"):
            actor.subscribe_everything(lambda sample: None)
        actor.alive()
        actor.write_status({"n": 1}, final=True)
    assert (tmp_path / "status.json").exists()
    with Role("recorder", "0", session, KEYS, metrics=False) as recorder:
        recorder.subscribe_everything(lambda sample: None)


def test_up_starts_and_stops_in_the_order_the_table_gives() -> None:
    roles = ["actor", "learner", "replay", "recorder", "predictor"]
    # the recorder hears everything; transitions, demand and priorities need their subscriber
    # (the replay) first; weights need their publisher (the learner) before the actors
    assert start_order(roles) == [["recorder"], ["predictor", "replay"], ["learner"], ["actor"]]
    assert waited_for(roles) == {"recorder", "replay", "learner"}
    assert start_order(["actor", "replay"]) == [["replay"], ["actor"]]


def test_a_cycle_of_orders_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    import risnoma.bus.net.keys as keys

    # batches "subscribers first" puts the learner before the replay; demand puts it after
    cyclic = tuple(dataclasses.replace(s, order="subscribers first") if s.kind == "batches" else s for s in KEY_TABLE)
    monkeypatch.setattr(keys, "KEY_TABLE", cyclic)
    with pytest.raises(ValueError, match="cycle"):
        keys.start_order(["replay", "learner"])


def test_a_wait_interrupted_past_its_deadline_returns() -> None:
    """A stop signal whose handler outlives the wait's timeout (a log write on a busy machine):
    `Inbox.get(timeout)` returns (CPython 3.11's `SimpleQueue.get(timeout)` blocks for good here:
    the replay's rare failed stop). Run in a child process, so a hang cannot hold up the tests."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import os, queue, signal, threading, time
        from risnoma.bus.role.core import Inbox
        q = Inbox()
        signal.signal(signal.SIGTERM, lambda s, f: time.sleep(0.05))
        threading.Thread(target=lambda: (time.sleep(0.005), os.kill(os.getpid(), signal.SIGTERM))).start()
        try:
            q.get(timeout=0.02)
        except queue.Empty:
            print("returned")
    """)
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=10).stdout
    except subprocess.TimeoutExpired:
        out = "hung"
    assert out.strip() == "returned"


def test_every_fires_once_per_interval() -> None:
    timer = Every(1.0, now=0.0)
    assert not timer.due(0.5) and timer.due(1.0) and not timer.due(1.5) and timer.due(2.1)
    assert not Every(0.0, now=0.0).due(100.0)  # 0: never


def test_rejects_count_by_what_and_source_and_log_the_first_few(caplog: pytest.LogCaptureFixture) -> None:
    rejects = Rejects(logging.getLogger("t"), loud=2, every_s=3600)
    with caplog.at_level(logging.WARNING):
        for i in range(10):
            rejects("weights", f"k{i % 2}", ValueError(f"bad {i}"))
    assert rejects.total == 10 and rejects.by_what == {"weights": 10} and rejects.by_source == {"k0": 5, "k1": 5}
    assert len(caplog.records) == 2


def _child(name: str, crashes: tuple[str, ...] = (), stop: dict | None = None) -> ChildState:
    role, ident = name.split("-")
    return ChildState(
        name=name,
        role=role,
        ident=ident,
        pid=None,
        alive=False,
        returncode=0,
        restart_in_s=None,
        restarts=len(crashes),
        crashes=crashes,
        log_path=Path(f"/logs/{name}.log"),
        stop=stop or {"exit": 0, "clean": True, "why": "stopped cleanly"},
        docs=({"counters": {"sent_transitions": 64, "env_steps": 64}},),
    )


def test_the_view_and_the_summary_read_a_snapshot(tmp_path: Path) -> None:
    snap = RunSnapshot(
        run="r",
        out=tmp_path,
        capture=None,
        budget="3 min",
        elapsed_s=12.0,
        children=(_child("actor-0", crashes=("killed by SIGKILL",)), _child("replay-0")),
        events=("actor-0 killed by SIGKILL; log /logs/actor-0.log; restart in 1 s",),
        problems=("actor-0 crashed (killed by SIGKILL); restarted; log /logs/actor-0.log",),
    )
    summary = build_summary(snap)
    assert not summary["ok"] and summary["problems"] == list(snap.problems)
    assert summary["actors"]["0"]["sent"] == 64 and summary["restarts"] == {"actor-0": 1, "replay-0": 0}
    view = LiveView(lambda: snap)
    lines = [str(line) for line in LiveView.crashed(snap)]
    assert lines == ["RESTARTED actor-0 x1: last killed by SIGKILL; log /logs/actor-0.log"]
    view.table(snap)  # renders without an `Up`


def test_a_bounded_inbox_drops_and_counts_what_does_not_fit() -> None:
    """`Inbox(max_bytes)`: an item is taken while less than the bound is queued (so one larger than
    the bound still passes alone), the rest is dropped and counted by kind; the caller (a Zenoh
    callback) never waits."""
    from risnoma.bus.role.core import Inbox

    q = Inbox(max_bytes=100, size=len, kind=lambda item: item[:1].decode())
    assert q.offer(b"x" * 60) and q.offer(b"y" * 60)  # 60 < 100 queued when the second came: taken
    assert q.bytes == 120 and len(q) == 2
    assert not q.offer(b"z" * 10) and not q.offer(b"zz") and q.dropped == {"z": 2}
    assert q.get_nowait() == b"x" * 60 and q.get_nowait() == b"y" * 60 and q.bytes == 0
    assert q.offer(b"w" * 500) and q.bytes == 500  # larger than the bound, into an empty inbox
