"""The figure scripts of experiments/ run end to end on tiny settings and write what they promise."""

from __future__ import annotations

import json
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.timeout(300), pytest.mark.xdist_group("processes")]


def _script(name: str, *args: str) -> subprocess.CompletedProcess:
    """`python -m risnoma.experiments.<name>`: the same script as `python experiments/<name>.py` (the path
    form is run below), and coverage, which matches the package by module name, can tell it is measured."""
    return subprocess.run(
        [sys.executable, "-m", f"risnoma.experiments.{name}", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=280,
    )


def test_algorithms_trains_each_algorithm_and_evaluates_it(tmp_path) -> None:
    proc = _script(
        "algorithms",
        "--algos",
        "dqn",
        "d3qn",
        "--frames",
        "1500",
        "--eval-episodes",
        "1",
        "--window",
        "5",
        "--out",
        str(tmp_path),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    meta = json.loads((tmp_path / "algorithms.json").read_text())
    assert set(meta["results"]) == {"dqn", "d3qn", "shortest"}
    assert all(r["arrived"] == 1.0 for r in meta["results"].values())
    rows = (tmp_path / "algorithms.csv").read_text().splitlines()
    assert rows[0] == "frames,dqn,d3qn" and rows[-1].startswith("1500,")
    assert (tmp_path / "algorithms.png").stat().st_size > 10_000
    assert "D3QN" in proc.stdout and "shortest" in proc.stdout


def test_elements_writes_one_row_per_curve_and_k(tmp_path) -> None:
    proc = _script("elements", "--elements", "10", "20", "--episodes", "1", "--vary", "order", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = json.loads((tmp_path / "elements-order.json").read_text())["rows"]
    assert sorted((r["curve"], r["elements"]) for r in rows) == sorted(
        (f"RIS-NOMA, {o} order", k) for o in ("optimal", "random", "fixed") for k in (10, 20)
    )
    by = {(r["curve"], r["elements"]): r["sum_rate"] for r in rows}
    assert by[("RIS-NOMA, optimal order", 20)] >= by[("RIS-NOMA, fixed order", 20)]  # the optimum is an optimum


@pytest.mark.parametrize(("flags", "named"), [(["--frames", "0"], "--frames"), (["--algos", "ppo"], "ppo")])
def test_bad_flags_are_refused(tmp_path, monkeypatch, capsys, flags, named) -> None:
    """The script as `python experiments/algorithms.py ...` runs it (in this process: the refusal comes
    before any training), exit 2 naming the flag, nothing written."""
    script = ROOT / "experiments" / "algorithms.py"
    monkeypatch.setattr(sys, "argv", [str(script), *flags, "--out", str(tmp_path / "out")])
    with pytest.raises(SystemExit) as exc:
        runpy.run_path(str(script), run_name="__main__")
    assert exc.value.code == 2 and named in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
