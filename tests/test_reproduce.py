"""`risnoma reproduce`: the whole pipeline on the smoke profile (real processes, `risnoma up` included),
stopped and resumed; the report and its figures; the convergence criterion; bad flags."""

from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from risnoma.experiments.points import Point
from risnoma.experiments.report import convergence_episode
from risnoma.experiments.reproduce import PROFILES, Runner, plan_points, settings_digest
from risnoma.experiments.store import Store

ROOT = Path(__file__).resolve().parents[1]


def _start(out: Path, mark: str, *flags: str) -> subprocess.Popen:
    env = {**os.environ, "RISNOMA_TEST_MARK": mark}
    return subprocess.Popen(
        [sys.executable, "-m", "risnoma.deploy.cli", "reproduce", "--smoke", "--out", str(out), *flags],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _marked(mark: str) -> list[int]:
    """Processes still alive that were started under `mark` (pool workers and `up` inherit it)."""
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            if f"RISNOMA_TEST_MARK={mark}".encode() in Path(f"/proc/{pid}/environ").read_bytes():
                state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
                if state != "Z":
                    found.append(int(pid))
        except OSError:
            continue
    return found


@pytest.mark.xdist_group("system")  # starts `up` and a pool of trainers: see pyproject.toml
@pytest.mark.timeout(900)
def test_smoke_reproduction_stops_resumes_and_reports(tmp_path) -> None:
    out, mark = tmp_path / "repro", uuid.uuid4().hex
    points = plan_points(PROFILES["smoke"])
    # Stopped part-way (SIGTERM, as a supervisor would): it says so, keeps what is done, leaves nothing running.
    proc = _start(out, mark)
    deadline = time.monotonic() + 400
    while len(list((out / "points").glob("*.json"))) < 3 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.5)
    assert proc.poll() is None, proc.communicate()[0][-3000:]
    proc.send_signal(signal.SIGTERM)
    text = proc.communicate(timeout=180)[0]
    assert proc.returncode == 130, text[-3000:]
    assert "run the same command to go on" in text
    kept = {p.stem for p in (out / "points").glob("*.json")}
    assert len(kept) >= 3
    deadline = time.monotonic() + 30
    while _marked(mark) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not _marked(mark), "reproduce left processes behind after SIGTERM"

    # Resumed: what was done is read back, the rest runs, and the report is written.
    proc = _start(out, mark)
    text = proc.communicate(timeout=700)[0]
    assert proc.returncode == 0, text[-4000:]
    assert f"{len(kept)} of {len(points)} points already done" in text
    assert {p.id for p in points} <= {p.stem for p in (out / "points").glob("*.json")}
    for figure in (
        "prediction.png",
        "convergence.png",
        "sum_rate_vs_k.png",
        "path_length_vs_k.png",
        "orders.png",
        "algorithms_vs_k.png",
        "trajectory_RIS-NOMA_K30.png",
        "rate_vs_path_K30.png",
    ):
        assert (out / figure).stat().st_size > 10_000, figure
    for data in ("prediction.csv", "convergence.csv", "convergence.json", "sum_rate_vs_k.csv", "rate_vs_path_K30.csv"):
        assert (out / data).stat().st_size > 50, data
    report = (out / "REPORT.md").read_text()
    for section in (
        "## Prediction",
        "## Convergence",
        "## Sum-rate against K",
        "## Path length",
        "## Decoding orders",
        "## Trajectories at K = 30",
        "## Where we agree with the paper",
        "## Simulation parameters",
    ):
        assert section in report, section
    assert "Missing points" not in report
    assert "| RIS-NOMA-2bit |" not in report and "| learned d3qn |" not in report  # rows of points not planned
    assert "6.44 dB" in report and "618" in report
    assert re.search(r"Largest gain of RIS-NOMA over Without-RIS-OMA: rate-aware -?\d+\.\d\d dB", report)
    # The learned point went through the real system: `up` ran, stopped cleanly, and its agent was evaluated.
    up = json.loads(next((out / "points").glob("up_*.json")).read_text())
    summary = json.loads((out / "runs" / up["id"] / "summary.json").read_text())
    assert summary["ok"] and not any(summary["restarts"].values())
    assert 0 < up["result"]["learned"]["sum_rate"] and set(up["result"]["orders"]) == {"optimal", "random", "fixed"}
    assert not _marked(mark)

    # A third run reads every point back and runs none (the report it would redraw is checked above).
    said = io.StringIO()
    runner = Runner(out, 2, Console(file=said, width=200))
    runner.run(points)
    assert f"{len(points)} of {len(points)} points already done" in said.getvalue(), said.getvalue()
    assert "points to run" not in said.getvalue() and not runner.failed


def test_a_point_run_with_another_spec_is_not_read_back(tmp_path) -> None:
    store = Store(tmp_path)
    point = Point("planners", {"scheme": "RIS-NOMA", "elements": 20, "order": "optimal", "sets": 10})
    store.put({"id": point.id, **point.spec(), "result": {}, "wall_s": 1.0})
    assert store.get(point) is not None
    other = Point("planners", {"scheme": "RIS-NOMA", "elements": 20, "order": "optimal", "sets": 30})
    assert other.id == point.id and store.get(other) is None  # same measurement, other budget: run again
    (tmp_path / "points" / f"{point.id}.json").write_text('{"id": "cut')  # a torn file is run again
    assert store.get(point) is None


def test_every_point_of_a_profile_has_its_own_id() -> None:
    for profile in PROFILES.values():
        ids = [p.id for p in plan_points(profile)]
        assert len(ids) == len(set(ids)), profile.name
        assert all("/" not in i and " " not in i for i in ids)


def test_convergence_criterion() -> None:
    rng = np.random.default_rng(0)
    steps = np.concatenate([np.zeros(300), np.full(700, 10.0)]) + rng.normal(0, 0.5, 1000)
    episode = convergence_episode(steps, window=50)
    assert 300 < episode <= 350  # the trailing mean crosses 90% of the way within one window of the step
    assert convergence_episode(np.full(1000, 3.0)) is None  # never improves
    assert convergence_episode(np.linspace(10, 0, 1000)) is None  # gets worse
    assert convergence_episode(np.arange(60.0)) is None  # too short to tell
    # A dip after the level is reached does not move it (a noisy plateau has many).
    late = steps.copy()
    late[800:830] = 0.0
    assert convergence_episode(late, window=50) == episode


@pytest.mark.parametrize(
    "flags, message",
    [(["--quick", "--full"], "choose one of"), (["--seeds", "1", "1"], "--seeds"), (["--jobs", "0"], "--jobs")],
)
def test_bad_flags_are_refused(tmp_path, flags, message, capsys) -> None:
    from risnoma.deploy.cli import main

    assert main(["reproduce", "--out", str(tmp_path), *flags]) == 2  # refused before anything is set up
    err = capsys.readouterr().err
    assert message in err and err.startswith("risnoma reproduce:")
    assert not (tmp_path / "points").exists()


def test_a_training_point_run_again_starts_its_curve_afresh(tmp_path) -> None:
    """A point cut short and run again must not append to the first attempt's episodes.csv."""
    from risnoma.actors.room import endpoint_sets
    from risnoma.experiments.points import run_point
    from risnoma.policy.room_config import RoomConfig

    (tmp_path / "candidates.json").write_text(json.dumps({"sets": endpoint_sets(RoomConfig(), 2, seed=1).tolist()}))
    point = Point("train", {"algo": "dqn", "scheme": "RIS-NOMA", "elements": 10, "seed": 0, "frames": 1500, "sets": 1})
    first = run_point(point, tmp_path)["result"]["curve"]["episode"]
    again = run_point(point, tmp_path)["result"]["curve"]["episode"]
    assert first == again == list(range(1, len(first) + 1)) and first  # 1,500 frames: a short curve


def test_a_learned_point_is_not_read_back_under_other_default_settings(tmp_path, monkeypatch) -> None:
    """`up` and `train` points carry a digest of the defaults they learn under (deploy/local.toml's
    role tables, the trainer's defaults): a point stored under other defaults is run again."""
    import risnoma.deploy.up_config as up_module

    points = plan_points(PROFILES["smoke"])
    up = next(p for p in points if p.kind == "up")
    train = next(p for p in points if p.kind == "train")
    assert up.params["settings"] == settings_digest("up") and train.params["settings"] == settings_digest("train")
    store = Store(tmp_path / "out")
    store.put({"id": up.id, **up.spec(), "result": {}})
    assert store.get(up) is not None
    changed = tmp_path / "local.toml"
    text = up_module.DEFAULT_CONFIG.read_text()
    assert "demo_envs = 16" in text
    changed.write_text(text.replace("demo_envs = 16", "demo_envs = 0"))
    monkeypatch.setattr(up_module, "DEFAULT_CONFIG", changed)
    again = next(p for p in plan_points(PROFILES["smoke"]) if p.id == up.id)
    assert again.params["settings"] != up.params["settings"] and store.get(again) is None
    # `train` points learn with the same file's [learner] table (the cell table, ...), as `risnoma train` does
    assert "cell_embedding = 16" in text
    changed.write_text(text.replace("cell_embedding = 16", "cell_embedding = 0"))
    assert settings_digest("train") != train.params["settings"]


def test_the_report_shows_a_point_learned_under_earlier_defaults_and_says_so(tmp_path) -> None:
    """Not read back for running (it is learned again), but the report's figures keep it, flagged,
    rather than dropping a section; another measurement (another seed, budget) is never taken for it."""
    from risnoma.experiments.report.common import Points

    points = plan_points(PROFILES["smoke"])
    train = next(p for p in points if p.kind == "train")
    store = Store(tmp_path)
    earlier = {**train.spec()["params"], "settings": "0123456789ab"}
    store.put({"id": train.id, "kind": "train", "params": earlier, "result": {}})
    assert store.get(train) is None and store.get(train, earlier_settings=True) is not None
    pts = Points(tmp_path, points)
    assert list(pts.earlier) == [train.id] and train.id in pts.records and train.id not in pts.missing
    store.put({"id": train.id, "kind": "train", "params": {**earlier, "seed": 99}, "result": {}})
    assert store.get(train, earlier_settings=True) is None
    assert train.id in Points(tmp_path, points).missing


def test_only_runs_the_points_of_the_kinds_named(tmp_path, monkeypatch) -> None:
    """`--only up`: the `up` points run, every other kind is left (and said so); the candidates
    are done already here, so they are read back, not run."""
    points = plan_points(PROFILES["smoke"])
    candidates = next(p for p in points if p.kind == "candidates")
    Store(tmp_path).put({"id": candidates.id, **candidates.spec(), "result": {"sets": 2}, "wall_s": 1.0})
    ran: list[str] = []

    def fake(self: Runner, p: Point) -> tuple[None, str]:
        ran.append(p.kind)
        return None, "not run by this test"

    monkeypatch.setattr(Runner, "_run_here", fake)
    monkeypatch.setattr(Runner, "_run_pool", lambda self, pts: [self._finish(p, *fake(self, p)) for p in pts])
    said = io.StringIO()
    runner = Runner(tmp_path, 2, Console(file=said, width=200))
    runner.run(points, only={"up"})
    assert ran == ["up"] * sum(p.kind == "up" for p in points) and ran
    others = sum(p.kind not in ("up", "candidates") for p in points)
    assert f"{others} points of other kinds than up left for later" in said.getvalue(), said.getvalue()
    # Where the candidates are missing, they run first, whatever `only` says: the others read them.
    ran.clear()
    (tmp_path / "points" / f"{candidates.id}.json").unlink()

    def fake_candidates(self: Runner, p: Point) -> tuple[dict | None, str | None]:
        if p.kind == "candidates":
            ran.append(p.kind)
            return {"id": p.id, **p.spec(), "result": {"sets": 2}, "wall_s": 0.0}, None
        return fake(self, p)

    monkeypatch.setattr(Runner, "_run_here", fake_candidates)
    Runner(tmp_path, 2, Console(file=io.StringIO(), width=200)).run(points, only={"up"})
    assert ran == ["candidates"] + ["up"] * sum(p.kind == "up" for p in points)


def test_the_learned_gain_of_the_ris_is_judged_at_every_k(tmp_path) -> None:
    """REPORT.md's verdict on learned RIS-NOMA against learned Without-RIS-NOMA (one agent, trained
    at one K: without a RIS, K changes nothing): yes only where RIS-NOMA is above it at every K."""
    from risnoma.experiments.report.common import Points, Report
    from risnoma.experiments.report.rates import sum_rate_section
    from risnoma.experiments.store import SCHEMES

    def verdict(learned: dict[int, float]) -> tuple:
        rows = [
            {"scheme": s, "order": "optimal", "policy": "rate-aware", "elements": k, "sum_rate": 200.0 + k}
            for s in SCHEMES
            for k in (10, 30)
        ]
        rows += [
            {"scheme": "RIS-NOMA", "order": "optimal", "policy": "learned (up)", "elements": k, "sum_rate": v}
            for k, v in learned.items()
        ]
        rows.append(
            {
                "scheme": "Without-RIS-NOMA",
                "order": "optimal",
                "policy": "learned (up)",
                "elements": 20,
                "sum_rate": 220.0,
            }
        )
        plan = [  # what the rows measured (the tables show the rows of planned points)
            Point(
                "planners" if r["policy"] == "rate-aware" else "up", {"scheme": r["scheme"], "elements": r["elements"]}
            )
            for r in rows
        ]
        rep = Report(tmp_path, None, Points(tmp_path, plan), rows, ["sum_rate_vs_k.png"])
        sum_rate_section(rep)
        return next(v for v in rep.verdicts if v[0].startswith("RIS-NOMA beats Without-RIS-NOMA"))[1:]

    assert verdict({10: 225.0, 30: 238.0}) == ("yes", "2/2 K", True)
    assert verdict({10: 219.0, 30: 238.0}) == ("yes", "1/2 K", False)


@pytest.mark.parametrize(("field", "on"), [("conv_channels", (8,)), ("lr_decay_updates", 40_000)])
def test_a_setting_added_later_and_left_off_keeps_the_points_learned_before(monkeypatch, field, on) -> None:
    """`NEW_SETTINGS_OFF`: a new [learner] switch at its off value leaves the training points'
    digest as it was (they were learned without it); switched on, it makes them stale."""
    import dataclasses

    import risnoma.experiments.reproduce as reproduce
    import risnoma.learner.train as train

    stored = settings_digest("train")
    real = train.system_defaults

    def switched_on():  # type: ignore[no-untyped-def]
        d = real()
        return dataclasses.replace(d, learner=dataclasses.replace(d.learner, **{field: on}))

    monkeypatch.setattr(train, "system_defaults", switched_on)
    assert settings_digest("train") != stored
    monkeypatch.setattr(train, "system_defaults", real)
    others = {k: v for k, v in reproduce.NEW_SETTINGS_OFF.items() if k[1] != field}
    monkeypatch.setattr(reproduce, "NEW_SETTINGS_OFF", others)
    assert settings_digest("train") != stored  # without its rule the new key alone changes it


def test_an_order_inside_the_seeds_intervals_is_stated_unresolved() -> None:
    from risnoma.experiments.report.common import UNRESOLVED, ranked_first

    assert ranked_first((400.0, 10.0), [(450.0, 10.0), (500.0, 5.0)], lower_is_better=True) is True
    assert ranked_first((407.0, 25.0), [(412.0, 16.0), (417.0, 75.0)], lower_is_better=True) == UNRESOLVED
    assert ranked_first((500.0, 5.0), [(400.0, 10.0), (490.0, 20.0)], lower_is_better=True) is False
    assert ranked_first((233.0, 1.5), [(220.0, 2.0)], lower_is_better=False) is True
    assert ranked_first((233.0, float("nan")), [(220.0, float("nan"))], lower_is_better=False) == UNRESOLVED


def test_the_wall_time_span_names_the_end_day_when_the_points_ran_on_several() -> None:
    from risnoma.experiments.report.common import _span

    one_day = [{"finished": "2026-12-15T04:49:00", "wall_s": 600.0}, {"finished": "2026-12-15T03:32:00", "wall_s": 600}]
    assert _span(one_day) == "1 h 27 min (2026-12-15 03:22 to 04:49)"
    resumed = [*one_day, {"finished": "2026-12-24T05:52:00", "wall_s": 60.0}]
    assert _span(resumed) == "218 h 30 min (2026-12-15 03:22 to 2026-12-24 05:52)"
    assert _span([{"wall_s": 5.0}]) == "-"


def test_the_tables_leave_out_the_rows_the_profile_plans_no_point_for(tmp_path) -> None:
    from risnoma.experiments.report.common import Points, Report

    plan = [
        Point("planners", {"scheme": "RIS-NOMA", "elements": 10, "order": "optimal"}),
        Point("planners", {"scheme": "Without-RIS-OMA", "elements": 10, "order": "optimal"}),
        Point("planners", {"scheme": "Without-RIS-NOMA", "elements": 20, "order": "optimal"}),
        Point("up", {"scheme": "RIS-NOMA", "elements": 30}),
        Point("up", {"scheme": "Without-RIS-NOMA", "elements": 20}),
        Point("train", {"algo": "d3qn", "scheme": "RIS-NOMA", "elements": 20, "seed": 0}),
        Point("train", {"algo": "dqn", "scheme": "RIS-NOMA", "elements": 10, "seed": 0}),
    ]
    done = [{"scheme": "RIS-NOMA", "elements": k, "order": "optimal", "policy": "rate-aware"} for k in (10, 30)]
    rep = Report(tmp_path, None, Points(tmp_path, plan), done, [])  # none of the points done: planned is enough
    assert rep.ks == [10, 30]
    assert rep.planned("RIS-NOMA", "rate-aware") and rep.planned("RIS-NOMA", "bound")
    assert rep.planned("Without-RIS-OMA", "shortest") and not rep.planned("RIS-OMA", "rate-aware")
    assert rep.planned("RIS-NOMA", "learned (up)") and not rep.planned("RIS-OMA", "learned (up)")
    assert rep.planned("Without-RIS-NOMA", "learned (up)")  # learned without a RIS: K does not matter
    assert not rep.planned("Without-RIS-NOMA", "rate-aware")  # its planners at K = 20 only, not a column
    assert not rep.planned("RIS-NOMA", "learned d3qn")  # trained at K = 20, not a column here
    assert rep.planned("RIS-NOMA", "learned dqn") and not rep.planned("RIS-NOMA", "learned double")


def test_a_done_point_without_its_run_folder_is_named_so_in_the_trajectories_section(tmp_path) -> None:
    from risnoma.experiments.report.common import Points, Report
    from risnoma.experiments.report.trajectories import K_SHOW, _fig_trajectories, trajectories_section

    point = Point("up", {"scheme": "RIS-NOMA", "elements": K_SHOW})
    Store(tmp_path).put({**point.spec(), "id": point.id, "result": {"learned": {"per_set_sum_rate": [1.0, 2.0]}}})
    pts = Points(tmp_path, [point])
    shown, figures = _fig_trajectories(pts, tmp_path)  # its runs/ folder (the evaluation's episodes) is not here
    assert figures == []
    rep = Report(tmp_path, None, pts, [], [])
    trajectories_section(rep, shown, figures)
    said = "\n".join(rep.md)
    assert f"is done, `points/{point.id}.json`, but its run's evaluation" in said, said
    assert "no learned RIS-NOMA point" not in said
    empty = Report(tmp_path, None, Points(tmp_path, []), [], [])
    trajectories_section(empty, {}, [])
    assert f"(no learned RIS-NOMA point at K = {K_SHOW})" in "\n".join(empty.md)
