"""`risnoma run` (what `make run` runs): the main job on the embedded default configuration.

`risnoma up` on this machine with `deploy/local.toml`: router, replay, learner, predictor, two
actors and the recorder, for a few minutes; then the summary, the final greedy evaluation and its
trajectory figure, and the MCAP capture of every message, all under `runs/<run>/`.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="risnoma run", description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=3.0, help="training budget once everything is up")
    parser.add_argument("--actors", type=int, default=2, help="actor processes")
    parser.add_argument("--port", type=int, default=0, help="router port on 127.0.0.1 (0: a free one)")
    args = parser.parse_args(argv)
    from risnoma.deploy import up

    run = time.strftime("run-%Y%m%d-%H%M%S")
    out = Path("runs") / run
    code = up.main(["--minutes", str(args.minutes), "--actors", str(args.actors), "--port", str(args.port),
                    "--run", run, "--out", str(out), "--capture", str(out / "capture.mcap")])
    if code == 0:
        print(f"\nlook inside the capture:  .venv/bin/risnoma inspect {out / 'capture.mcap'}")
        print(f"evaluate the policy:      .venv/bin/risnoma evaluate --checkpoint {out / 'checkpoint'} "
              f"--policy all --out {out / 'evaluation'}")
    return code
