"""`risnoma run` (what `make run` runs): the main job on the embedded default configuration.

`risnoma up` on this machine with `deploy/local.toml`: router, replay, learner, predictor, two
actors and the recorder, for a few minutes; then the summary, the final greedy evaluation and its
trajectory figure, the optimal endpoint pair among the predictor's candidates, and the MCAP
capture of every message, all under `runs/<run>/`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import tyro


@dataclass
class RunConfig:
    """The main job: the whole system on this machine for a few minutes, then its results.
    Example: risnoma run --minutes 5"""

    minutes: float = 3.0
    """training budget once everything is up"""
    actors: int = 2
    """actor processes"""
    port: int = 0
    """router port on 127.0.0.1 (0: a free one)"""


def main(argv: list[str]) -> int:
    args = tyro.cli(RunConfig, args=argv, prog="risnoma run")
    from risnoma.deploy import up

    run = time.strftime("run-%Y%m%d-%H%M%S")
    out = Path("runs") / run
    code = up.main(
        [
            "--minutes",
            str(args.minutes),
            "--actors",
            str(args.actors),
            "--port",
            str(args.port),
            "--run",
            run,
            "--out",
            str(out),
            "--capture",
            str(out / "capture.mcap"),
        ]
    )
    if code == 0:
        print(f"\nlook inside the capture:  .venv/bin/risnoma inspect {out / 'capture.mcap'}")
        print(
            f"evaluate the policy:      .venv/bin/risnoma evaluate --checkpoint {out / 'checkpoint'} "
            f"--policy all --out {out / 'evaluation'}"
        )
    return code
