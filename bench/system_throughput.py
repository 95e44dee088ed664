"""The distributed system against the single-process trainer, on this machine, in one run.

    python bench/system_throughput.py [--seconds 90]

Runs, each for the same wall time once everything is up: the single-process trainer
(`learner.train.train`, rooms + buffer + learner in one process), then `risnoma up` with one and
with two actors. Reports env steps/s, transitions/s into the replay, learner updates/s, and the
replay's backlog (sent - received when the budget ends, before the drain) and the most messages
queued in the replay unhandled, with ratios to the reference. Rates of `risnoma up` are measured
over its budget's window only (from when every actor is producing), from its summary.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import threading
import time
from pathlib import Path

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "local.toml"


def single_process(seconds: float, out: Path) -> dict[str, float]:
    import torch

    from risnoma.learner.train import TrainConfig, train
    from risnoma.policy.room_config import RoomConfig

    torch.set_num_threads(1)
    stop = threading.Event()
    cfg = TrainConfig(single_process=True, frames=10**9, out=out, progress=False, eval_episodes=0, warmup_frames=1000)
    timer = threading.Timer(seconds, stop.set)
    started = time.monotonic()
    timer.start()
    result = train(cfg, RoomConfig(), stop)
    elapsed = time.monotonic() - started
    timer.cancel()
    c = result.counters
    return {
        "env_steps_per_s": c["frames"] / elapsed,
        "transitions_per_s": c["frames"] / elapsed,
        "updates_per_s": c["updates"] / elapsed,
        "backlog": 0,
        "queue_max": 0,
    }


def distributed(actors: int, seconds: float, out: Path) -> dict[str, float]:
    run = f"bench{actors}-{int(time.time())}"
    from risnoma.deploy.up_config import up_command

    cmd = up_command(
        DEPLOY, run, out / run, "--actors", str(actors), "--minutes", str(seconds / 60), "--no-predictor", "--no-view"
    )
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    b = json.loads((out / run / "summary.json").read_text())["budget"]
    start, end, t = b["at_start"], b["at_end"], max(b["seconds"], 1e-9)  # the budget's window only

    def rate(key: str) -> float:
        return (end[key] - start[key]) / t

    return {
        "env_steps_per_s": rate("env_steps"),
        "transitions_per_s": rate("received"),
        "updates_per_s": rate("updates"),
        "backlog": end["sent"] - end["received"],
        "queue_max": b["replay_queue_max"],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=90.0, help="wall time of each configuration")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        rows = {"single process": single_process(args.seconds, out / "single")}
        for n in (1, 2):
            rows[f"up, {n} actor{'s' * (n > 1)}"] = distributed(n, args.seconds, out)
    ref = rows["single process"]
    print(
        f"\n{'configuration':<16} {'env steps/s':>12} {'transitions/s':>14} {'updates/s':>10} "
        f"{'x ref upd':>9} {'backlog':>8} {'queue max':>9}"
    )
    for name, r in rows.items():
        print(
            f"{name:<16} {r['env_steps_per_s']:>12.0f} {r['transitions_per_s']:>14.0f} {r['updates_per_s']:>10.1f} "
            f"{r['updates_per_s'] / max(ref['updates_per_s'], 1e-9):>9.2f} {r['backlog']:>8.0f} "
            f"{r['queue_max']:>9.0f}"
        )
    print(
        "backlog: transitions sent - received when the budget ends, as the status files say (they lag by up to\n"
        "half a second); queue max: the most messages the replay had received but not yet handled, sampled\n"
        "every half second over the run (a few: it keeps up; it grows when the replay falls behind)."
    )


if __name__ == "__main__":
    main()
