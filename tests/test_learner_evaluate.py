"""Evaluation: every policy reports arrival for every episode; the CLIs of train and evaluate."""

from __future__ import annotations

import json
import signal
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from risnoma.learner import evaluate as ev
from risnoma.learner import train as tr
from risnoma.policy.room_config import RoomConfig

pytestmark = pytest.mark.xdist_group("learner_evaluate")  # the module's fixtures run once: its tests stay on one worker

ROOM_TOML = """
[room]
elements = 10
start_band = [[1.0, 3.5], [1.0, 1.4]]
goal_band = [[1.0, 3.5], [0.0, 0.5]]

[learner]
hidden = [64, 64]

[replay]
batch_size = 32
"""


@pytest.fixture(autouse=True, scope="module")
def _restore_signals() -> Iterator[None]:
    """The CLIs install SIGINT/SIGTERM handlers (bus.role.process); give pytest its own back."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    for sig, handler in saved.items():
        signal.signal(sig, handler)


@pytest.fixture(scope="module")
def run(_restore_signals: None, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`risnoma train --single-process` on the small room from a config file (no final evaluation)."""
    folder = tmp_path_factory.mktemp("cli")
    (folder / "room.toml").write_text(ROOM_TOML)
    code = tr.main(
        [
            "--single-process",
            "--config",
            str(folder / "room.toml"),
            "--frames",
            "600",
            "--envs",
            "4",
            "--warmup-frames",
            "200",
            "--out",
            str(folder / "run"),
            "--no-progress",
            "--eval-episodes",
            "0",
            "--lr",
            "0.002",
        ]
    )
    assert code == 0
    return folder


def test_train_cli_applies_file_and_flags(run: Path) -> None:
    state = json.loads((run / "run" / "checkpoint" / "state.json").read_text())
    assert state["learner"]["hidden"] == [64, 64]  # from the file's [learner]
    assert state["extra"]["replay"]["batch_size"] == 32  # from the file's [replay], as the replay service reads it
    assert state["learner"]["lr"] == pytest.approx(0.002)  # from the flag
    assert state["room"]["elements"] == 10 and state["nvec"] == [8, 8, 5, 5, 5, 4, 4, 4]
    assert state["counters"]["frames"] >= 600 and state["counters"]["updates"] > 0


def test_plain_train_trains(tmp_path: Path) -> None:
    """`risnoma train` is the one-process trainer with or without --single-process (kept as a no-op)."""
    assert (
        tr.main(
            [
                "--frames",
                "64",
                "--envs",
                "4",
                "--warmup-frames",
                "32",
                "--out",
                str(tmp_path / "plain"),
                "--no-progress",
                "--eval-episodes",
                "0",
            ]
        )
        == 0
    )
    assert (tmp_path / "plain" / "checkpoint" / "state.json").exists()


def test_every_policy_reports_arrival_for_every_episode(run: Path, tmp_path: Path) -> None:
    room = ev.room_of_checkpoint(run / "run" / "checkpoint")
    summary = ev.evaluate_run(run / "run" / "checkpoint", room, episodes=3, seed=7, out=tmp_path)
    assert set(summary) == set(ev.POLICY_NAMES)
    for name, s in summary.items():
        assert len(s["episodes"]) == 3, name
        for episode in s["episodes"]:
            assert isinstance(episode["arrived"], bool), name
            assert len(episode["path_length"]) == room.robots and 0 < episode["steps"] <= episode["horizon"]
        assert s["mean"]["arrived"] == pytest.approx(np.mean([e["arrived"] for e in s["episodes"]]))
    report = json.loads((tmp_path / "report.json").read_text())
    assert np.asarray(report["endpoints"]).shape == (3, room.robots, 4)
    steps = json.loads((tmp_path / "trajectories.json").read_text())["policies"]
    for name in ev.POLICY_NAMES:
        for episode, trace in zip(summary[name]["episodes"], steps[name], strict=True):
            n = episode["steps"]
            assert len(trace["positions"]) == n + 1 and np.asarray(trace["positions"]).shape[1:] == (room.robots, 2)
            assert len(trace["phases"]) == len(trace["powers"]) == len(trace["order"]) == len(trace["rates"]) == n
            assert sorted(trace["order"][0]) == list(range(room.robots))
            assert sum(map(sum, trace["rates"])) == pytest.approx(episode["sum_rate"], rel=1e-4)
    for name in ev.POLICY_NAMES:
        assert (tmp_path / f"trajectory_{name}.png").stat().st_size > 10_000
    assert (tmp_path / "rates.png").stat().st_size > 10_000


def test_evaluate_cli_json_and_endpoint_file(run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sets = [[[1.25, 1.35, 1.45, 0.35], [2.25, 1.25, 2.05, 0.45], [3.05, 1.15, 3.45, 0.25]]]
    (tmp_path / "sets.json").write_text(json.dumps({"sets": sets}))
    code = ev.main(
        [
            "--checkpoint",
            str(run / "run" / "checkpoint"),
            "--policy",
            "shortest",
            "--endpoints",
            str(tmp_path / "sets.json"),
            "--json",
        ]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["shortest", "optimal"] and isinstance(out["shortest"]["episodes"][0]["arrived"], bool)
    assert out["optimal"]["policy"] == "shortest" and out["optimal"]["candidates"] == 1  # the sets ranked
    assert (run / "run" / "optimal_endpoints.json").exists()  # beside the checkpoint without --out


def test_evaluate_cli_rejects_learned_without_checkpoint() -> None:
    assert ev.main(["--policy", "learned"]) == 2


def test_bad_endpoint_file(tmp_path: Path) -> None:
    (tmp_path / "bad.json").write_text("[[1, 2, 3]]")
    with pytest.raises(ValueError, match="shape"):
        ev.load_endpoint_file(tmp_path / "bad.json")


GOOD_SET = [[1.05, 5.45, 2.05, 0.55], [4.05, 5.45, 4.05, 0.55], [6.05, 5.45, 6.05, 0.55]]


@pytest.mark.parametrize(
    ("robot", "row", "message"),
    [
        (1, [1.05, 5.45, 4.05, 0.55], "endpoint set 1: the starts of robots 0 and 1 are 0 cell(s) apart"),
        (2, [6.05, 4.95, 6.05, 0.55], "endpoint set 1, robot 2: start (6.05, 4.95) is not in the start band"),
        (0, [1.5, 2.0, 2.05, 0.55], "endpoint set 1, robot 0: start position (1.5, 2.0) is inside an obstacle"),
        (1, [4.05, 5.45, 4.05, 1.25], "endpoint set 1, robot 1: goal (4.05, 1.25) is not in the goal band"),
        (2, [6.05, 5.45, 4.15, 0.55], "endpoint set 1: the goals of robots 1 and 2 are 1 cell(s) apart"),
    ],
)
def test_evaluate_cli_rejects_bad_endpoint_sets(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], robot: int, row: list[float], message: str
) -> None:
    bad = [list(r) for r in GOOD_SET]
    bad[robot] = row
    (tmp_path / "sets.json").write_text(json.dumps([GOOD_SET, bad]))
    assert ev.main(["--policy", "shortest", "--endpoints", str(tmp_path / "sets.json"), "--json"]) == 2
    captured = capsys.readouterr()
    assert f"risnoma evaluate: {message}" in captured.err
    assert "Traceback" not in captured.err and captured.out == ""
    (tmp_path / "sets.json").write_text(json.dumps([GOOD_SET]))
    assert ev.main(["--policy", "shortest", "--endpoints", str(tmp_path / "sets.json"), "--json"]) == 0
    assert (tmp_path / "optimal_endpoints.json").exists()  # beside the candidates, not in the working folder


def test_learned_policy_checks_the_room(run: Path) -> None:
    learner = ev.load_checkpoint(run / "run" / "checkpoint")[0]
    with pytest.raises(ValueError, match="does not fit"):
        ev.evaluate_policy(RoomConfig(), "learned", np.zeros((1, 3, 4)), learner)


def test_train_cli_resume_keeps_the_checkpoint_network(run: Path, tmp_path: Path) -> None:
    before = json.loads((run / "run" / "checkpoint" / "state.json").read_text())
    code = tr.main(
        [
            "--single-process",
            "--resume",
            str(run / "run" / "checkpoint"),
            "--config",
            str(run / "room.toml"),
            "--frames",
            str(before["counters"]["frames"] + 300),
            "--envs",
            "4",
            "--warmup-frames",
            "100",
            "--out",
            str(tmp_path),
            "--no-progress",
            "--eval-episodes",
            "0",
        ]
    )
    assert code == 0
    after = json.loads((tmp_path / "checkpoint" / "state.json").read_text())
    assert after["learner"]["hidden"] == [64, 64]  # taken from the checkpoint, no flag needed
    assert after["counters"]["frames"] >= before["counters"]["frames"] + 300
    assert after["counters"]["updates"] > before["counters"]["updates"]
