"""TensorBoard curves of `risnoma train` (torchrl's TensorboardLogger beside the CSV files): the
event files read back hold the loss by update count and the final evaluation's scalars."""

from __future__ import annotations

import csv
import logging
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from risnoma.learner import metrics
from risnoma.learner.train import main as tr_main

# The small room of test_learner_train: three robots near the AP, K = 10, a small network.
ROOM_TOML = """
[room]
elements = 10
start_band = [[1.0, 3.5], [1.0, 1.4]]
goal_band = [[1.0, 3.5], [0.0, 0.5]]

[learner]
hidden = [32]
"""


@pytest.fixture
def restore_signals() -> Iterator[None]:
    """`main` installs SIGINT/SIGTERM handlers (bus.role.process); give pytest its own back."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    for sig, handler in saved.items():
        signal.signal(sig, handler)


def test_train_writes_loss_and_evaluation_scalars(tmp_path: Path, restore_signals: None) -> None:
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (tmp_path / "room.toml").write_text(ROOM_TOML)
    out = tmp_path / "run"
    flags = "--frames 1600 --envs 4 --warmup-frames 200 --replay.batch-size 32 --no-progress --eval-episodes 1"
    assert tr_main(["--config", str(tmp_path / "room.toml"), "--out", str(out), *flags.split()]) == 0
    board = EventAccumulator(str(out / "tensorboard" / "train"))
    board.Reload()
    tags = set(board.Tags()["scalars"])
    assert {"loss", "td_abs", "eps", "recent_sum_rate", "eval_sum_rate", "eval_arrived"} <= tags
    loss = board.Scalars("loss")
    steps = [e.step for e in loss]
    assert len(steps) >= 3 and steps == sorted(set(steps)) and steps[0] > 0  # one point per update count
    rows = [r for r in csv.DictReader((out / "metrics.csv").open()) if r["loss"]]
    assert steps[-1] == int(rows[-1]["updates"])  # the same curve as metrics.csv, by update count
    assert loss[-1].value == pytest.approx(float(rows[-1]["loss"]), rel=1e-4)
    (evaluation,) = board.Scalars("eval_sum_rate")
    assert evaluation.step == steps[-1] and evaluation.value > 0
    assert board.Scalars("eval_arrived")[0].value in (0.0, 1.0)  # one episode: arrived or not


def test_without_tensorboard_the_csv_stays_and_the_log_says_so_once(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # `import tensorboard` raises ImportError
    metrics._say_no_tensorboard.cache_clear()
    with caplog.at_level(logging.INFO, logger="risnoma.learner"):
        assert metrics.tensorboard_logger("train", tmp_path) is None
        assert metrics.tensorboard_logger("train", tmp_path) is None
    said = [r for r in caplog.records if "tensorboard is not installed" in r.getMessage()]
    assert len(said) == 1
    assert not list(tmp_path.iterdir())  # nothing written
