"""Algorithm 2's last line: the predictor writes its candidate sets to a file (no bus), `risnoma
evaluate --endpoints FILE` ranks every one under the learned policy, deterministically, and the
ranking is a file `evaluate --endpoints` reads back."""

from __future__ import annotations

import json
import signal
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import forked
import numpy as np
import pytest

from risnoma.learner.checkpoint import save_checkpoint
from risnoma.learner.evaluate import load_endpoint_file
from risnoma.learner.loss import Learner
from risnoma.learner.optimal import rank
from risnoma.policy.config import LearnerConfig
from risnoma.policy.room_config import RoomConfig

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker

ROOM = RoomConfig(elements=10)


@dataclass
class _Report:
    sum_rate: float
    arrived: bool
    qos_violations: int = 0
    refused: int = 0


def test_rank_puts_arrived_first_then_sum_rate_then_fewer_violations() -> None:
    reports = [
        _Report(90.0, False),
        _Report(50.0, True, 3),
        _Report(70.0, True),
        _Report(50.0, True, 1),
        _Report(70.0, True),
    ]
    assert rank(reports) == [
        2,
        4,
        3,
        1,
        0,
    ]  # 70 (earlier first), 70, 50 (1 QoS), 50 (3 QoS), the one that does not arrive


@pytest.fixture(autouse=True)
def _restore_signals() -> Iterator[None]:
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    for sig, handler in saved.items():
        signal.signal(sig, handler)


def test_predictor_file_then_evaluate_ranks_every_candidate(tmp_path: Path) -> None:
    room_toml = tmp_path / "room.toml"
    room_toml.write_text("[room]\nelements = 10\n")
    candidates = tmp_path / "endpoints.json"
    fit = forked.run(
        [
            "predictor",
            "--config",
            str(room_toml),
            "--n",
            "12",
            "--seed",
            "1",
            "--retries",
            "0",
            "--p",
            "1",
            "--d",
            "0",
            "--q",
            "0",
            "--epochs",
            "5",
            "--out",
            str(candidates),
            "--no-serve",
        ],
        tmp_path / "predictor.log",
        timeout=300,
    )
    assert fit.returncode == 0, fit.output()[-2000:]
    sets = load_endpoint_file(candidates)
    assert sets.shape == (12, ROOM.robots, 4)
    save_checkpoint(
        tmp_path / "checkpoint", Learner(LearnerConfig(hidden=(32,)), ROOM.obs_dim, ROOM.nvec, seed=3), room=ROOM
    )

    from risnoma.learner.evaluate import main

    docs = []
    for k in range(2):
        out = tmp_path / f"eval{k}"
        assert (
            main(
                [
                    "--checkpoint",
                    str(tmp_path / "checkpoint"),
                    "--endpoints",
                    str(candidates),
                    "--out",
                    str(out),
                    "--policy",
                    "learned",
                ]
            )
            == 0
        )
        docs.append(json.loads((out / "optimal_endpoints.json").read_text()))
        assert (out / "optimal_trajectory.png").stat().st_size > 0
    doc = docs[0]
    assert doc == {**docs[1], "figure": doc["figure"]}  # deterministic: the same numbers twice
    assert doc["candidates"] == 12 and sorted(doc["candidate_index"]) == list(range(12))
    for name in ("sum_rate", "arrived", "qos_violations", "refused", "steps"):
        assert len(doc[name]) == 12, name
    # best first by the rule, and the chosen one is the first
    keys = [(not a, -s) for a, s in zip(doc["arrived"], doc["sum_rate"], strict=True)]
    assert keys == sorted(keys)
    assert doc["chosen"]["endpoints"] == doc["sets"][0] and doc["chosen"]["sum_rate"] == doc["sum_rate"][0]
    assert np.allclose(np.asarray(doc["sets"]), sets[doc["candidate_index"]])
    # the ranking file is itself an endpoints file
    assert np.allclose(load_endpoint_file(tmp_path / "eval0" / "optimal_endpoints.json"), np.asarray(doc["sets"]))
