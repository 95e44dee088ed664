"""What each role costs its host, and how long `up` takes to start: forked roles against their own interpreters.

    python bench/role_memory.py [--rounds 2] [--seconds 30] [--actors 2]

Runs `risnoma up` (router, recorder, predictor with a small fit, replay, learner, N actors) for
--seconds of budget, alternately with the fork server (the default) and with `--no-fork`, --rounds
times each, and reads every run's summary.json: each role's peak PSS (proportional set size: a
page shared by k processes counts 1/k in each, so the sum over processes is what the host
holds; the sum of their peaks bounds it), that sum, the start-up (launch until every actor produced its first batch) and the
learner's updates/s in the budget window. Prints the medians per mode and the ratios fork/no-fork;
the last line reads `role memory fork/no-fork: R` (R: the sum over processes).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy" / "local.toml"


def one_run(fork: bool, seconds: float, actors: int, out: Path) -> dict:
    from risnoma.deploy.up_config import up_command

    name = f"{'fork' if fork else 'nofork'}-{int(time.time() * 1000)}"
    folder = out / name
    cmd = up_command(
        DEPLOY,
        f"mem-{name}-{os.getpid()}",
        folder,
        "--actors",
        str(actors),
        "--minutes",
        str(seconds / 60),
        "--capture",
        str(folder / "run.mcap"),
        "--capture-exclude",
        "replay/batches/**",
        "--predictor-flags=--n 20 --p 1 --d 0 --q 0 --epochs 10",
        "--no-view",
        *([] if fork else ["--no-fork"]),
    )
    launched = time.monotonic()
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=900)
    wall = time.monotonic() - launched
    summary = json.loads((folder / "summary.json").read_text())
    if proc.returncode != 0 or not summary["ok"]:
        raise SystemExit(f"{name}: up exited {proc.returncode}; problems {summary['problems']}\n{proc.stdout[-3000:]}")
    b = summary["budget"]
    updates_per_s = (b["at_end"]["updates"] - b["at_start"]["updates"]) / max(b["seconds"], 1e-9)
    return {
        "fork": fork,
        "pss": summary["pss_mb"],
        "all": sum(summary["pss_mb"].values()),
        "startup_s": summary["startup_s"],
        "updates_per_s": updates_per_s,
        "wall_s": wall,
    }


def _roles(pss: dict[str, float]) -> dict[str, float]:
    """Per role (actor-0, actor-1 -> actor: their mean)."""
    by: dict[str, list[float]] = {}
    for name, mb in pss.items():
        by.setdefault(name.rsplit("-", 1)[0] if name[-1].isdigit() else name, []).append(mb)
    return {role: statistics.mean(v) for role, v in by.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--actors", type=int, default=2)
    args = p.parse_args()
    runs = []
    with tempfile.TemporaryDirectory(prefix="role-memory-") as tmp:
        for k in range(args.rounds):
            for fork in (True, False):
                r = one_run(fork, args.seconds, args.actors, Path(tmp))
                runs.append(r)
                print(
                    f"round {k + 1} {'fork   ' if fork else 'no-fork'}: all {r['all']:6.0f} MB, start-up "
                    f"{r['startup_s']:5.1f} s, {r['updates_per_s']:5.1f} updates/s; "
                    + ", ".join(f"{n} {v:.0f}" for n, v in r["pss"].items()),
                    flush=True,
                )
    med = {}
    for fork in (True, False):
        mine = [r for r in runs if r["fork"] == fork]
        roles = [_roles(r["pss"]) for r in mine]
        med[fork] = {
            "all": statistics.median(r["all"] for r in mine),
            "startup_s": statistics.median(r["startup_s"] for r in mine),
            "updates_per_s": statistics.median(r["updates_per_s"] for r in mine),
            "roles": {role: statistics.median(x.get(role, 0.0) for x in roles) for role in roles[0]},
        }
    names = list(dict.fromkeys([*med[True]["roles"], *med[False]["roles"]]))
    print(f"\nmedians over {args.rounds} rounds ({args.actors} actors; peak PSS in MB, an actor: the mean of them)")
    print(f"  {'':14s} {'fork':>8s} {'no-fork':>8s} {'ratio':>6s}")
    for role in names:
        a, b = med[True]["roles"].get(role, 0.0), med[False]["roles"].get(role, 0.0)
        print(f"  {role:14s} {a:8.0f} {b:8.0f} {a / b if b else float('nan'):6.2f}")
    for key, label in (("all", "all processes"), ("startup_s", "start-up s"), ("updates_per_s", "updates/s")):
        a, b = med[True][key], med[False][key]
        print(f"  {label:14s} {a:8.1f} {b:8.1f} {a / b:6.2f}")
    print(f"start-up fork/no-fork: {med[True]['startup_s'] / med[False]['startup_s']:.2f}")
    print(f"role memory fork/no-fork: {med[True]['all'] / med[False]['all']:.2f}")


if __name__ == "__main__":
    main()
