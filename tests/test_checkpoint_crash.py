"""A replay that dies at any step of a checkpoint keeps every transition it acknowledged; a
learner that dies between its checkpoint's two renames resumes from the previous one.

The checkpoint writes its files, fsyncs them, swaps the folder into place and fsyncs the parent,
then deletes the log segments the checkpoint now holds (`bus.role.files`, `replay.log`). Every step is
marked by `bus.role.files.crash_point`; here the replay's checkpoint is stopped at each of them in
turn (an exception that nothing in the replay catches, as a SIGKILL there would), and a new replay
on the same folders restores and replays its log: everything acknowledged before is there, once.
A power cut is the same cut with the page cache lost: what the fsyncs made durable is what a kill
at that step leaves (the fsyncs themselves are not observable from a test).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from risnoma.bus.net.keys import Keys
from risnoma.bus.net.session import BusConfig, open_session
from risnoma.bus.role import files
from risnoma.bus.testing import free_port, transition_batch
from risnoma.bus.wire.codec import encode
from risnoma.bus.wire.messages import RunDims
from risnoma.learner.checkpoint import find_checkpoint, load_checkpoint, save_checkpoint
from risnoma.learner.loss import Learner
from risnoma.policy.config import LearnerConfig
from risnoma.replay.config import ReplayConfig
from risnoma.replay.service import Args, ReplayService

DIMS = RunDims()
KEYS = Keys("crash")
BATCH = 16


class _Killed(BaseException):
    """Stands for SIGKILL: no `except Exception` in the replay stops it."""


@pytest.fixture(scope="module")
def session() -> Iterator[zenoh.Session]:
    s = open_session(BusConfig(mode="router", connect=[], listen=[f"tcp/127.0.0.1:{free_port()}"]))
    yield s
    s.close()


def _replay(folder: Path, session: zenoh.Session) -> ReplayService:
    cfg = ReplayConfig(capacity=10_000, checkpoint_dir=folder / "replay")
    return ReplayService(Args(replay=cfg, id="0"), session, DIMS)


def _feed(replay: ReplayService, seqs: range) -> None:
    for seq in seqs:
        tb = transition_batch(BATCH, DIMS, seed=seq, actor_id="0", seq=seq)
        replay.handle("transitions", KEYS.transitions("0"), encode(tb))
    replay.sync(force=True)


def _acknowledged(replay: ReplayService) -> list[list[int]]:
    """The seq ranges the replay would acknowledge now (held and on disk)."""
    return replay.held.last().get("0", [])


def _steps(folder: Path, session: zenoh.Session) -> list[str]:
    """Every crash point a second checkpoint passes (the first has no earlier folder to set aside)."""
    seen: list[str] = []
    replay = _replay(folder, session)
    _feed(replay, range(0, 5))
    replay.checkpoint()
    _feed(replay, range(5, 10))
    mp = pytest.MonkeyPatch()
    mp.setattr(files, "crash_point", seen.append)
    try:
        replay.checkpoint()
    finally:
        mp.undo()
    return seen


def test_a_replay_killed_at_any_step_of_a_checkpoint_keeps_every_acknowledged_transition(
    tmp_path: Path, session: zenoh.Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    steps = _steps(tmp_path / "dry", session)
    for expected in ("wrote transitions.safetensors", "wrote state.json", "old set aside", "new in place"):
        assert expected in steps, steps
    assert any(s.startswith("dropped segment") for s in steps), steps
    for k, step in enumerate(steps):
        folder = tmp_path / f"at{k}"
        replay = _replay(folder, session)
        _feed(replay, range(0, 5))
        replay.checkpoint()
        _feed(replay, range(5, 10))
        acked = _acknowledged(replay)
        assert acked == [[0, 9]]

        def crash(at: str, step: str = step) -> None:
            if at == step:
                raise _Killed(step)

        monkeypatch.setattr(files, "crash_point", crash)
        with pytest.raises(_Killed):
            replay.checkpoint()
        monkeypatch.undo()
        assert replay.log is not None
        replay.log.close()

        again = _replay(folder, session)
        again.restore()
        again.replay_log()
        assert _acknowledged(again) == acked, f"killed after {step!r}"
        assert len(again.buffer) == 10 * BATCH, f"killed after {step!r}: {len(again.buffer)} transitions"
        assert again.counters["inserts"] == 10 * BATCH  # from the checkpoint and the log: each counted once
        _feed(again, range(10, 12))  # and it goes on: a checkpoint over what the crash left
        again.checkpoint()
        assert again.log is not None
        again.log.close()
        third = _replay(folder, session)
        third.restore()
        third.replay_log()
        assert len(third.buffer) == 12 * BATCH and _acknowledged(third) == [[0, 11]], f"killed after {step!r}"
        assert third.counters["inserts"] == 12 * BATCH
        assert third.log is not None
        third.log.close()


@pytest.mark.parametrize("step", ["wrote state.json", "old set aside", "new in place"])
def test_a_learner_killed_while_checkpointing_resumes_from_a_whole_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, step: str
) -> None:
    learner = Learner(LearnerConfig(hidden=(8,)), DIMS.obs_dim, DIMS.nvec)
    path = tmp_path / "checkpoint"
    save_checkpoint(path, learner, {"updates": 1})

    def crash(at: str) -> None:
        if at == step:
            raise _Killed(step)

    monkeypatch.setattr(files, "crash_point", crash)
    with pytest.raises(_Killed):
        save_checkpoint(path, learner, {"updates": 2})
    monkeypatch.undo()
    found = find_checkpoint(path)
    assert found is not None, f"killed after {step!r}: no checkpoint left"
    _, state = load_checkpoint(found)
    assert state["counters"]["updates"] == (2 if step == "new in place" else 1)
