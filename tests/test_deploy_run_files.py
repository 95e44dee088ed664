"""`up`'s ranking of the predictor's candidates after training (`deploy.run_files.rank_candidates`):
forked from the run's fork server where there is one, a fresh `risnoma evaluate` where not
(`--no-fork`, `--ray`); either way a ranking that fails is said in the summary, not raised. (A
ranking that works: tests/test_system_up.py's accounting run, forked.)"""

from __future__ import annotations

import json
from pathlib import Path

import forked
import pytest

from risnoma.deploy import run_files
from risnoma.deploy.run_files import rank_candidates

pytestmark = [pytest.mark.timeout(120), pytest.mark.xdist_group("processes")]


def _run_folder(tmp_path: Path) -> Path:
    out = tmp_path / "run"
    (out / "logs").mkdir(parents=True)
    (out / "checkpoint").mkdir()  # a folder, but no checkpoint in it
    (out / "endpoints.json").write_text(json.dumps({"sets": [[[1.05, 5.45, 1.05, 0.55]] * 3]}))
    return out


@pytest.mark.parametrize("fork", [True, False], ids=["forked", "fresh"])
def test_a_ranking_that_fails_is_reported_with_its_log(tmp_path, monkeypatch, fork) -> None:
    out = _run_folder(tmp_path)
    server = forked.server() if fork else None
    if fork:  # forked, not a fresh interpreter: a Popen here would fail the test
        monkeypatch.setattr(run_files.subprocess, "Popen", lambda *a, **k: pytest.fail("not forked"))
    result = rank_candidates(out, True, server)
    monkeypatch.undo()
    log = out / "logs" / "optimal.log"
    assert set(result) == {"failed"} and "`risnoma evaluate --endpoints` exited with" in result["failed"], result
    assert str(log) in result["failed"] and "risnoma evaluate: " in log.read_text()  # evaluate's own error line
    assert not (out / "optimal_endpoints.json").exists()


def test_a_ranking_that_cannot_start_is_reported(tmp_path) -> None:
    class Gone:  # a fork server that answers alive but cannot fork (it died in between)
        def alive(self) -> bool:
            return True

        def launch(self, *args: object, **kwargs: object) -> None:
            raise EOFError("the fork server closed its socket")

    result = rank_candidates(_run_folder(tmp_path), True, Gone())  # type: ignore[arg-type]
    assert result == {"failed": "the ranking did not start: the fork server closed its socket"}


def test_no_predictor_or_no_candidates_skip_the_ranking(tmp_path) -> None:
    assert "--no-predictor" in rank_candidates(tmp_path, False)["skipped"]
    assert "wrote no candidate sets" in rank_candidates(tmp_path, True)["skipped"]
    (tmp_path / "endpoints.json").write_text("{}")
    assert "no checkpoint" in rank_candidates(tmp_path, True)["skipped"]
