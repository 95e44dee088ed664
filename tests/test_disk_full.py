"""A full disk under the replay's log and checkpoint and the learner's checkpoint (a small tmpfs,
filled up). The replay says so once, acknowledges nothing it cannot make durable (the actors hold
those batches), keeps serving samples from memory and acknowledges everything once space returns;
nothing acknowledged is lost. The learner's checkpoint fails with a clear error, leaves no partial
folder and keeps the previous checkpoint whole."""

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
