"""Wall seconds to a target return: the single-process trainer against `risnoma up`, same two cores.

    python bench/time_to_target.py [--seeds 3 4 5] [--actors 1 2] [--max-minutes 4]
                                   [--target rate-aware|shortest|greedy|NUMBER] [--fraction 0.8] [--sets 10]

Each run is a real command line, timed from its launch to when it is stopped (SIGINT at
--max-minutes, or at its own end): `risnoma train --frames 140000` (one process, one thread:
acting and learning take turns) and `risnoma up --actors N --no-predictor` (router, replay,
learner, N actors on both cores), all on `deploy/local.toml`, seeded alike. The learner of each
writes its online network to snapshots/ every --snapshot-every-s (a millisecond each; no
evaluation inside the timed run). Afterwards every snapshot is rolled out greedily on the same
--sets held-out endpoint sets (drawn with a seed no run trains or evaluates on), and a run's time
to target is the launch-relative time of its first snapshot whose mean trajectory sum-rate reaches
the target: 0.8 of the `rate-aware` planner's on those sets by default (`shortest` is no bar
here: an untrained network's masked greedy already matches it). Sample efficiency is reported too:
updates and transitions at the target.

Prints one row per run, then per configuration the median and range over seeds, and the ratios
up/single of the medians; the last line reads `time-to-target up/single: R` (R for the most
actors), so a script can read it. A run that never reaches the target counts as its whole wall
time, marked `>`.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy" / "local.toml"
HELD_OUT_SEED = 987_654


def _config(out: Path, seed: int, snapshot_s: float) -> Path:
    """deploy/local.toml with this run's seeds, snapshots on, and no periodic evaluation."""
    import tomllib

    import tomli_w

    data = tomllib.loads(DEPLOY.read_text())
    data.setdefault("learner_service", {}).update({"seed": seed, "snapshot_every_s": snapshot_s, "eval_every_s": 0})
    data.setdefault("actor", {})["seed"] = seed
    path = out / f"system-{seed}.toml"
    path.write_bytes(tomli_w.dumps(data).encode())
    return path


def _watch_inserts(status: Path, series: list[tuple[float, int]], done: threading.Event) -> None:
    """(time, transitions inserted by the replay) every second, from its status file."""
    while not done.wait(1.0):
        for path in sorted(status.glob("replay-0.*.json")):
            try:
                doc = json.loads(path.read_text())
            except (OSError, ValueError):
                continue
            series.append((time.time(), int(doc.get("counters", {}).get("inserts", 0))))


def run_one(kind: str, seed: int, actors: int, args: argparse.Namespace, out: Path) -> dict:
    """Launch one configuration, stop it at the wall cap, return its folder and timing."""
    name = f"{kind}{actors if kind == 'up' else ''}-s{seed}"
    folder = out / name
    config = _config(out, seed, args.snapshot_every_s)
    if kind == "single":
        cmd = [sys.executable, "-m", "risnoma.deploy.cli", "train", "--config", str(config), "--frames", "140000",
               "--seed", str(seed), "--out", str(folder), "--snapshot-every-s", str(args.snapshot_every_s),
               "--eval-episodes", "0", "--no-progress"]
    else:
        cmd = [sys.executable, "-m", "risnoma.deploy.cli", "up", "--config", str(config), "--actors", str(actors),
               "--minutes", str(args.max_minutes), "--no-predictor", "--no-view", "--port", "0",
               "--run", f"ttt-{name}-{os.getpid()}", "--out", str(folder)]
    series: list[tuple[float, int]] = []
    done = threading.Event()
    watcher = threading.Thread(target=_watch_inserts, args=(folder / "status", series, done), daemon=True)
    log = open(out / f"{name}.log", "w")
    launched = time.time()
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    watcher.start()
    try:
        proc.wait(timeout=args.max_minutes * 60)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)  # a clean stop, as a person would
        try:
            proc.wait(timeout=180)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    finally:
        done.set()
        log.close()
    wall = time.time() - launched
    return {"name": name, "kind": kind, "actors": actors if kind == "up" else 0, "seed": seed, "folder": folder,
            "launched": launched, "wall_s": wall, "exit": proc.returncode, "inserts": series}


def score(run: dict, room, sets, target: float) -> dict:  # type: ignore[no-untyped-def]
    """Roll out the run's snapshots in time order until one reaches `target` (then the last one)."""
    from risnoma.learner.checkpoint import learner_from_snapshot, read_snapshots
    from risnoma.learner.evaluate import evaluate_policy, summarise

    snaps = read_snapshots(run["folder"])  # both write <out>/snapshots/

    def rate(i: int) -> float:
        meta, tensors = snaps[i]
        return float(summarise(evaluate_policy(room, "learned", sets, learner_from_snapshot(meta, tensors)))
                     ["mean"]["sum_rate"])

    hit = None
    for i in range(len(snaps)):
        if rate(i) >= target:
            hit = i
            break
    final = rate(len(snaps) - 1) if snaps else float("nan")
    row = {**{k: run[k] for k in ("name", "kind", "actors", "seed", "wall_s", "exit")}, "snapshots": len(snaps),
           "final_sum_rate": final, "reached": hit is not None}
    if hit is None:
        row.update(seconds=run["wall_s"], updates=None, transitions=None)
        return row
    meta = snaps[hit][0]
    row["seconds"] = meta["time"] - run["launched"]
    row["updates"] = meta["updates"]
    if "frames" in meta:
        row["transitions"] = meta["frames"]
    else:  # the replay's inserts at that moment (its status file, sampled every second)
        before = [n for t, n in run["inserts"] if t <= meta["time"]]
        row["transitions"] = before[-1] if before else None
    return row


def _median(rows: list[dict], key: str) -> tuple[float, float, float]:
    vals = [r[key] for r in rows if r[key] is not None]
    return (statistics.median(vals), min(vals), max(vals)) if vals else (float("nan"),) * 3


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[3, 4, 5])
    p.add_argument("--actors", type=int, nargs="+", default=[1, 2])
    p.add_argument("--max-minutes", type=float, default=4.0, help="wall cap of each run from its launch")
    p.add_argument("--target", default="rate-aware", help="a planner (shortest, greedy, rate-aware) or a sum-rate")
    p.add_argument("--fraction", type=float, default=0.8, help="of the planner's sum-rate that is the target")
    p.add_argument("--sets", type=int, default=10, help="held-out endpoint sets")
    p.add_argument("--snapshot-every-s", type=float, default=10.0)
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "time_to_target")
    args = p.parse_args()
    import torch

    torch.set_num_threads(1)
    from risnoma.actors.room import RoomConfig, RoomEnv
    from risnoma.bus.roles import read_toml
    from risnoma.learner.evaluate import evaluate_policy, summarise

    room = RoomConfig.from_dict(read_toml(DEPLOY).get("room", {}))
    sets = RoomEnv(room, batch_size=[1], seed=HELD_OUT_SEED).draw_endpoint_sets(args.sets)
    planners = {name: float(summarise(evaluate_policy(room, name, sets))["mean"]["sum_rate"])
                for name in ("shortest", "greedy", "rate-aware")}
    target = args.fraction * planners[args.target] if args.target in planners else float(args.target)
    what = f"{args.fraction:g} x {args.target}" if args.target in planners else "given"
    print(f"held-out sets: {args.sets} (seed {HELD_OUT_SEED}); planners' sum-rate on them: "
          + ", ".join(f"{k} {v:.1f}" for k, v in planners.items()) + f"; target {target:.1f} ({what})")
    print(f"each run capped at {args.max_minutes:g} min from its launch; snapshots every {args.snapshot_every_s:g} s",
          flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    plan = [("single", 0)] + [("up", n) for n in sorted(args.actors, reverse=True)]
    rows = []
    for seed in args.seeds:
        for kind, n in plan:
            run = run_one(kind, seed, n, args, args.out)
            row = score(run, room, sets, target)
            rows.append(row)
            mark = "" if row["reached"] else ">"
            print(f"{row['name']:>10}: exit {row['exit']}, wall {row['wall_s']:6.1f} s, to target {mark}{row['seconds']:6.1f} s, "
                  f"updates {row['updates']}, transitions {row['transitions']}, final sum-rate "
                  f"{row['final_sum_rate']:.1f} ({row['snapshots']} snapshots)", flush=True)
    (args.out / "results.json").write_text(json.dumps({"target": target, "planners": planners, "rows": rows},
                                                      indent=1, default=str))
    print(f"\n{'config':>8} {'reached':>8} {'median s':>9} {'range s':>15} {'updates':>9} {'transitions':>12} "
          f"{'final sum-rate':>15}")
    medians = {}
    for kind, n in plan:
        mine = [r for r in rows if r["kind"] == kind and r["actors"] == n]
        label = "single" if kind == "single" else f"up {n}"
        med, lo, hi = _median(mine, "seconds")
        medians[label] = med
        upd, tr, fin = _median(mine, "updates")[0], _median(mine, "transitions")[0], _median(mine, "final_sum_rate")[0]
        print(f"{label:>8} {sum(r['reached'] for r in mine):>5}/{len(mine):<2} {med:>9.1f} {lo:>7.1f}-{hi:<7.1f} "
              f"{upd:>9.0f} {tr:>12.0f} {fin:>15.1f}")
    for n in sorted(args.actors):
        print(f"time-to-target up {n}/single: {medians[f'up {n}'] / medians['single']:.2f}")
    n = max(args.actors)
    print(f"time-to-target up/single: {medians[f'up {n}'] / medians['single']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
