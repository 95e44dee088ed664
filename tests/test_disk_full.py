"""A full disk under the replay's log and checkpoint and the learner's checkpoint (a small tmpfs,
filled up). The replay says so once, acknowledges nothing it cannot make durable (the actors hold
those batches), keeps serving samples from memory and acknowledges everything once space returns;
nothing acknowledged is lost. The learner's checkpoint fails with a clear error, leaves no partial
folder and keeps the previous checkpoint whole. The recorder finishes its part while it still fits
(a sound file), pauses, counts what it drops and goes on in the next part once space returns; a
write that fails outright leaves the part cut at its last whole chunk and the recorder running."""

from __future__ import annotations

import logging
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from risnoma.bus.net.keys import Keys
from risnoma.bus.net.session import BusConfig, open_session
from risnoma.bus.testing import free_port, transition_batch
from risnoma.bus.wire.codec import encode
from risnoma.bus.wire.messages import RunDims
from risnoma.replay.config import ReplayConfig
from risnoma.replay.service import Args, ReplayService

DIMS = RunDims()
KEYS = Keys("disk")
BATCH = 16


@pytest.fixture
def disk(tmp_path: Path) -> Iterator[Path]:
    """A 16 MiB tmpfs (needs root, as CI and this machine have)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(mnt)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.fixture
def session() -> Iterator[zenoh.Session]:
    s = open_session(BusConfig(mode="router", connect=[], listen=[f"tcp/127.0.0.1:{free_port()}"]))
    yield s
    s.close()


def _replay(folder: Path, session: zenoh.Session) -> ReplayService:
    return ReplayService(
        Args(replay=ReplayConfig(capacity=10_000, checkpoint_dir=folder / "replay"), id="0"), session, DIMS
    )


def _feed(replay: ReplayService, seqs: range) -> None:
    for seq in seqs:
        tb = transition_batch(BATCH, DIMS, seed=seq, actor_id="0", seq=seq)
        replay.handle("transitions", KEYS.transitions("0"), encode(tb))
    replay.sync(force=True)


def _fill(folder: Path) -> Path:
    """Write zeros into `folder` until the disk is full; returns the file to delete."""
    filler = folder / "filler"
    with open(filler, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * (64 << 10))
        except OSError:
            pass
    return filler


def test_a_full_disk_holds_acknowledgements_until_space_returns(
    disk: Path, session: zenoh.Session, caplog: pytest.LogCaptureFixture
) -> None:
    replay = _replay(disk, session)
    _feed(replay, range(0, 5))
    assert replay.durable == {"0": [[0, 4]]}
    filler = _fill(disk)
    with caplog.at_level(logging.ERROR, logger="risnoma.replay.log"):
        _feed(replay, range(5, 10))  # nothing raises
        assert replay.log is not None and replay.log.error is not None
        for _ in range(3):  # retries while still full: said once
            replay.log._retry_at = 0.0
            replay.sync(force=True)
    said = [r for r in caplog.records if "nothing new acknowledged" in r.getMessage()]
    assert len(said) == 1 and "No space left on device" in said[0].getMessage(), [r.getMessage() for r in said]
    assert "bytes free" in said[0].getMessage() and str(disk) in said[0].getMessage()
    assert replay.durable == {"0": [[0, 4]]}  # the batches it cannot make durable are not acknowledged
    status = replay.snapshot()
    assert "No space left" in status["disk_error"] and status["log_held"] >= 5
    # It keeps serving from memory, and a checkpoint neither raises nor leaves a partial folder.
    assert len(replay.buffer) == 10 * BATCH and len(replay.buffer.sample(8, "l0", 0)) == 8
    replay.checkpoint()
    assert not list(disk.glob(".replay.tmp-*"))
    # Space returns: the held records are written and everything is acknowledged.
    filler.unlink()
    replay.log._retry_at = 0.0
    replay.sync(force=True)
    assert replay.log.error is None and replay.snapshot()["disk_error"] is None
    assert replay.durable == {"0": [[0, 9]]}
    _feed(replay, range(10, 12))
    assert replay.durable == {"0": [[0, 11]]}
    replay.log.close()
    # A restart finds every acknowledged transition, once.
    again = _replay(disk, session)
    again.restore()
    again.replay_log()
    assert len(again.buffer) == 12 * BATCH and again.held.last() == {"0": [[0, 11]]}
    assert again.log is not None
    again.log.close()


def test_a_learner_checkpoint_on_a_full_disk_fails_cleanly_and_keeps_the_last_one(disk: Path) -> None:
    from risnoma.learner.checkpoint import find_checkpoint, load_checkpoint, save_checkpoint
    from risnoma.learner.loss import Learner
    from risnoma.policy.config import LearnerConfig

    learner = Learner(LearnerConfig(hidden=(64, 64)), DIMS.obs_dim, DIMS.nvec)
    path = disk / "checkpoint"
    save_checkpoint(path, learner, {"updates": 1})
    filler = _fill(disk)
    with pytest.raises(OSError, match="No space left"):
        save_checkpoint(path, learner, {"updates": 2})
    assert sorted(p.name for p in disk.iterdir()) == ["checkpoint", "filler"]  # no partial folder left
    found = find_checkpoint(path)
    assert found == path and load_checkpoint(found)[1]["counters"]["updates"] == 1
    filler.unlink()
    save_checkpoint(path, learner, {"updates": 3})
    assert load_checkpoint(path)[1]["counters"]["updates"] == 3


def _leave_free(folder: Path, free: int) -> Path:
    """A file that leaves about `free` bytes of `folder`'s disk free; returns it (to delete)."""
    import shutil

    filler = folder / "filler"
    with open(filler, "wb") as f:
        f.write(b"\0" * max(0, shutil.disk_usage(folder).free - free))
    return filler


def _record_until(recorder, session: zenoh.Session, done, what: str, timeout: float = 60.0) -> None:  # type: ignore[no-untyped-def]
    """Put incompressible 32-KiB messages under the run's prefix until `done()`."""
    import os
    import time

    deadline, i = time.monotonic() + timeout, 0
    while not done():
        assert time.monotonic() < deadline, f"no {what} within {timeout:.0f} s"
        session.put(f"{KEYS.prefix}/junk/{i % 4}", os.urandom(32 << 10))
        i += 1
        time.sleep(0.002)


def _summary_loads(path: Path) -> int:
    """Messages in the summary that mcap's seeking reader loads (a cut file raises here)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None, f"{path} has no summary"
    return int(summary.statistics.message_count)


def test_the_recorder_finishes_its_part_before_the_disk_is_full_and_goes_on_when_space_returns(
    disk: Path, session: zenoh.Session, caplog: pytest.LogCaptureFixture
) -> None:
    from risnoma.bus.capture.record import Recorder

    filler = _leave_free(disk, 8 << 20)
    recorder = Recorder(session, KEYS, disk / "run.mcap", chunk_bytes=64 << 10, min_free_bytes=4 << 20)
    with caplog.at_level(logging.ERROR, logger="risnoma.bus.capture.record"):
        recorder.start()
        try:
            _record_until(recorder, session, lambda: recorder.disk_full, "pause for the full disk")
            _record_until(recorder, session, lambda: recorder.dropped_no_space >= 20, "messages dropped while full")
            said = [r.getMessage() for r in caplog.records if "recording is paused" in r.getMessage()]
            assert len(said) == 1 and str(disk) in said[0] and "MiB free" in said[0], said
            assert _summary_loads(disk / "run.mcap") > 0  # finished while it fitted: sound
            filler.unlink()
            _record_until(recorder, session, lambda: not recorder.disk_full, "the next part once space returned")
            _record_until(recorder, session, lambda: recorder.written_bytes > (6 << 20), "messages in the next part")
        finally:
            recorder.stop()
    assert recorder.parts == [disk / "run.mcap", disk / "run.2.mcap"] and not recorder.cut_parts
    assert all(_summary_loads(p) > 0 for p in recorder.parts)
    assert recorder.dropped_no_space >= 20


def test_a_recorder_write_that_fails_cuts_the_part_and_the_recorder_keeps_running(
    disk: Path, session: zenoh.Session
) -> None:
    from risnoma.bus.capture.reading import Capture
    from risnoma.bus.capture.record import Recorder

    recorder = Recorder(session, KEYS, disk / "run.mcap", chunk_bytes=64 << 10, min_free_bytes=0)
    recorder._room_left = lambda _bytes: True  # type: ignore[method-assign]  # the disk fills between two looks
    recorder.start()
    try:
        _record_until(recorder, session, lambda: recorder.written >= 40, "messages written")
        filler = _fill(disk)  # full at once: the next chunk's write fails
        _record_until(recorder, session, lambda: recorder.disk_full, "the failed write noticed")
        assert recorder.cut_parts == [disk / "run.mcap"] and recorder._thread is not None
        assert recorder._thread.is_alive()  # no crash
        filler.unlink()
        _record_until(recorder, session, lambda: not recorder.disk_full, "the next part once space returned")
        _record_until(recorder, session, lambda: len(recorder.parts) == 2 and recorder.written >= 80, "more messages")
    finally:
        recorder.stop()  # finishes the second part; the first stays cut
    assert _summary_loads(disk / "run.2.mcap") > 0
    assert len(list(Capture(disk / "run.mcap").records())) >= 1  # the cut part's prefix reads back
