"""`up`'s ranking of the predictor's candidates after training (`deploy.run_files.rank_candidates`):
forked from the run's fork server where there is one, a fresh `risnoma evaluate` where not
(`--no-fork`, `--ray`); either way a ranking that fails is said in the summary, not raised. (A
ranking that works: tests/test_system_up.py's accounting run, forked.)"""

from __future__ import annotations

import json

import forked
import pytest

from risnoma.deploy.run_files import rank_candidates

pytestmark = [pytest.mark.timeout(120), pytest.mark.xdist_group("processes")]


@pytest.mark.parametrize("fork", [True, False], ids=["forked", "fresh"])
def test_a_ranking_that_fails_is_reported_with_its_log(tmp_path, fork) -> None:
    out = tmp_path / "run"
    (out / "logs").mkdir(parents=True)
    (out / "checkpoint").mkdir()  # a folder, but no checkpoint in it
    (out / "endpoints.json").write_text(json.dumps({"sets": [[[1.05, 5.45, 1.05, 0.55]] * 3]}))
    result = rank_candidates(out, True, forked.server() if fork else None)
    log = out / "logs" / "optimal.log"
    assert set(result) == {"failed"} and "`risnoma evaluate --endpoints` exited with" in result["failed"], result
    assert str(log) in result["failed"] and "checkpoint" in log.read_text()  # evaluate's own error line
    assert not (out / "optimal_endpoints.json").exists()


def test_no_predictor_or_no_candidates_skip_the_ranking(tmp_path) -> None:
    assert "--no-predictor" in rank_candidates(tmp_path, False)["skipped"]
    assert "wrote no candidate sets" in rank_candidates(tmp_path, True)["skipped"]
    (tmp_path / "endpoints.json").write_text("{}")
    assert "no checkpoint" in rank_candidates(tmp_path, True)["skipped"]
