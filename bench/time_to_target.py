"""Wall seconds to a target return: the single-process trainer against `risnoma up`, same two cores.

    python bench/time_to_target.py [--seeds 3 4 5 6 7 8] [--actors 1 2] [--max-minutes 1.5]
                                   [--target rate-aware|shortest|greedy|NUMBER] [--fraction 0.6] [--sets 10]
                                   [--set replay.samples_per_insert=4 ...] [--no-single] [--smooth K]
                                   [--snapshot-every-s 2] [--greedy-net target|online]

Each run is a real command line, timed from its launch to when it is stopped (SIGINT at
--max-minutes, or at its own end): `risnoma train --frames 140000` (one process, one thread:
acting and learning take turns) and `risnoma up --actors N --no-predictor` (router, replay,
learner, N actors on both cores), all on `deploy/local.toml`, seeded alike. The learner of each
writes its networks to snapshots/ every --snapshot-every-s (a millisecond each; no evaluation
inside the timed run). Afterwards every snapshot is rolled out greedily (by the network
`[learner] greedy_net` names: the target network by default; --greedy-net to choose) on the same
--sets held-out endpoint sets (drawn with a seed no run trains or evaluates on), and a run's time
to target is the launch-relative time of its first snapshot whose mean trajectory sum-rate reaches
the target: 0.6 of the `rate-aware` planner's on those sets by default, with 0.5, 0.7 and 0.8 of
it reported beside (`shortest` is no bar here: an untrained network's masked greedy already
matches it). Sample efficiency is reported too: updates and transitions at the target. The curves
are kept (<out>/<run>.json): `--score-only` reports other targets from them without running again.
A greedy curve jumps by up to ~100 between snapshots, so the first snapshot at a target is partly
luck: `--smooth K` scores the mean of K consecutive snapshots instead (a target held for K - 1
intervals; its time is the window's last snapshot).

Prints one row per run, then per target and configuration the median and range over seeds, and
the ratios up/single of the medians; the last line reads `time-to-target up/single: R` (R for the
most actors, at the default target), so a script can read it. A run that never reaches the target
counts as the cap (--max-minutes), marked `>=`. Before that line, "where the time goes" splits each
configuration's time to the default target into start-up (its first update, extrapolated from the
snapshots' update counts) and updates / updates-per-second, and gives the ratio `up` would have at
the single process's number of updates: what start-up and update rate alone allow.

Tuning: `--set SECTION.KEY=VALUE` (repeatable; VALUE in TOML syntax) changes deploy/local.toml for
every run of this invocation, and `--no-single` skips the single-process runs (compare against an
earlier run's with `--score-only`, or keep them in the same --out).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import threading
import time
from pathlib import Path

from _harness import DEPLOY, ROOT, override, run_capped, stop_on_signals, train_command, write_config

HELD_OUT_SEED = 987_654


def _config(out: Path, seed: int, snapshot_s: float, settings: list[str]) -> Path:
    """deploy/local.toml with --set applied, this run's seeds, snapshots on, no periodic evaluation."""
    return write_config(
        out / f"system-{seed}.toml",
        settings,
        {"learner_service": {"seed": seed, "snapshot_every_s": snapshot_s, "eval_every_s": 0}, "actor": {"seed": seed}},
    )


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
    config = _config(out, seed, args.snapshot_every_s, args.set)
    if kind == "single":
        cmd = train_command(config, seed, 140_000, folder, "--snapshot-every-s", str(args.snapshot_every_s))
    else:
        from risnoma.deploy.up_config import up_command

        cmd = up_command(
            config,
            f"ttt-{name}-{os.getpid()}",
            folder,
            "--actors",
            str(actors),
            "--minutes",
            str(args.max_minutes),
            "--no-predictor",
            "--no-view",
        )
    series: list[tuple[float, int]] = []
    done = threading.Event()
    watcher = threading.Thread(target=_watch_inserts, args=(folder / "status", series, done), daemon=True)
    launched = time.time()
    watcher.start()
    try:
        with open(out / f"{name}.log", "w") as log:  # SIGINT at the cap (a clean stop); Ctrl-C stops it too
            code, wall = run_capped(cmd, log, cap_s=args.max_minutes * 60)
    finally:
        done.set()
    return {
        "name": name,
        "kind": kind,
        "actors": actors if kind == "up" else 0,
        "seed": seed,
        "folder": folder,
        "launched": launched,
        "wall_s": wall,
        "exit": code,
        "inserts": series,
    }


def curve(run: dict, room, sets, greedy_net: str | None = None) -> list[dict]:  # type: ignore[no-untyped-def]
    """Every snapshot of the run rolled out greedily on `sets`: launch-relative time, updates,
    transitions (the trainer's frames, or the replay's inserts at that moment) and sum-rate."""
    from risnoma.learner.checkpoint import learner_from_snapshot, read_snapshots
    from risnoma.learner.evaluate import evaluate_policy, summarise

    points = []
    for meta, tensors in read_snapshots(run["folder"]):  # both write <out>/snapshots/
        rate = summarise(evaluate_policy(room, "learned", sets, learner_from_snapshot(meta, tensors, greedy_net)))[
            "mean"
        ]
        if "frames" in meta:
            transitions = meta["frames"]
        else:
            before = [n for t, n in run["inserts"] if t <= meta["time"]]
            transitions = before[-1] if before else 0
        points.append(
            {
                "seconds": meta["time"] - run["launched"],
                "updates": meta["updates"],
                "transitions": transitions,
                "sum_rate": float(rate["sum_rate"]),
            }
        )
    return points


def at_target(record: dict, target: float, cap_s: float, smooth: int = 1) -> dict:
    """The first point of a run's curve at or above `target` (with `smooth` > 1: the first whose
    mean with the `smooth` - 1 points before it is); not reached: the cap, marked."""
    curve = record["curve"]
    for i in range(smooth - 1, len(curve)):
        if statistics.fmean(p["sum_rate"] for p in curve[i - smooth + 1 : i + 1]) >= target:
            return {**curve[i], "reached": True}
    return {"seconds": cap_s, "updates": None, "transitions": None, "reached": False}


def learning_clock(curve: list[dict], within_s: float = 40.0) -> tuple[float, float] | None:
    """(seconds after launch at which the learner's first update fell, updates per second after
    it): a least-squares line through the snapshots' update counts in the first `within_s`
    seconds. None with fewer than two snapshots that hold updates."""
    points = [(p["seconds"], p["updates"]) for p in curve if p["updates"] > 0 and p["seconds"] <= within_s]
    if len(points) < 2:
        return None
    slope, intercept = statistics.linear_regression(*zip(*points, strict=True))
    return (-intercept / slope, slope) if slope > 0 else None


def where_time_goes(records: list[dict], plan: list[tuple[str, int]], target: float, cap: float, smooth: int) -> None:
    """Each configuration's time to `target` as start-up + updates / rate (medians over seeds), and
    what `up` would take with the single process's number of updates: the ratio its start and
    update rate give; below it only by needing fewer updates than the single process."""
    rows = {}
    for kind, n in plan:
        label = "single" if kind == "single" else f"up {n}"
        mine = [r for r in records if r["kind"] == kind and r["actors"] == n]
        clocks = [c for c in (learning_clock(r["curve"]) for r in mine) if c is not None]
        reached = [h["updates"] for h in (at_target(r, target, cap, smooth) for r in mine) if h["reached"]]
        if clocks and reached:
            rows[label] = (
                statistics.median(c[0] for c in clocks),
                statistics.median(c[1] for c in clocks),
                statistics.median(reached),
            )
    if not rows:
        return
    print(f"\nwhere the time goes to {target:.1f} (medians; the first update extrapolated from the snapshots' counts)")
    print(f"{'config':>8} {'learns from s':>14} {'updates/s':>10} {'updates':>8} {'start + updates / rate':>23}")
    for label, (start, rate, updates) in rows.items():
        print(f"{label:>8} {start:>14.1f} {rate:>10.0f} {updates:>8.0f} {start + updates / rate:>21.1f} s")
    if "single" in rows:
        s_start, s_rate, s_updates = rows["single"]
        for label, (start, rate, _) in rows.items():
            if label != "single":
                ratio = (start + s_updates / rate) / (s_start + s_updates / s_rate)
                print(
                    f"{label} with the single process's {s_updates:.0f} updates: {start:.1f} + {s_updates:.0f} / {rate:.0f}"
                    f" = {start + s_updates / rate:.1f} s: {ratio:.2f} x the single process's time at equal updates"
                )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=[3, 4, 5, 6, 7, 8],
        help="one run of each configuration per seed (three seeds moved the 0.6 x ratio from 0.49 to 1.53)",
    )
    p.add_argument("--actors", type=int, nargs="+", default=[1, 2])
    p.add_argument(
        "--max-minutes",
        type=float,
        default=1.5,
        help="wall cap of each run from its launch (0.5-0.7 x are reached within it; 0.8 x is not in 4)",
    )
    p.add_argument("--target", default="rate-aware", help="a planner (shortest, greedy, rate-aware) or a sum-rate")
    p.add_argument("--fraction", type=float, default=0.6, help="of the planner's sum-rate that is the target")
    p.add_argument("--also", type=float, nargs="*", default=[0.5, 0.7, 0.8], help="more fractions to report")
    p.add_argument("--score-only", action="store_true", help="report from the curves of an earlier run in --out")
    p.add_argument("--sets", type=int, default=10, help="held-out endpoint sets")
    p.add_argument("--snapshot-every-s", type=float, default=2.0)
    p.add_argument(
        "--greedy-net",
        choices=["target", "online"],
        default=None,
        help="the network each snapshot acts with (default: the run's [learner] greedy_net); "
        "with --score-only, the kept snapshots are rolled out again by it",
    )
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "time_to_target")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="change deploy/local.toml for every run (repeatable), e.g. replay.samples_per_insert=4",
    )
    p.add_argument("--no-single", action="store_true", help="only the `up` runs")
    p.add_argument(
        "--smooth",
        type=int,
        default=1,
        metavar="K",
        help="score the mean of K consecutive snapshots (a target held, not one lucky snapshot); "
        "1: the first snapshot at the target",
    )
    args = p.parse_args()
    if args.smooth < 1:
        p.error(f"--smooth {args.smooth}: needs K >= 1")
    for setting in args.set:
        override({}, setting)  # a malformed --set fails before any run
    stop_on_signals()
    import torch

    torch.set_num_threads(1)
    from risnoma.actors.room import RoomEnv
    from risnoma.bus.role.options import read_toml
    from risnoma.learner.evaluate import evaluate_policy, summarise
    from risnoma.policy.room_config import RoomConfig

    room = RoomConfig.from_dict(read_toml(DEPLOY).get("room", {}))
    sets = RoomEnv(room, batch_size=[1], seed=HELD_OUT_SEED).draw_endpoint_sets(args.sets)
    planners = {
        name: float(summarise(evaluate_policy(room, name, sets))["mean"]["sum_rate"])
        for name in ("shortest", "greedy", "rate-aware")
    }
    target = args.fraction * planners[args.target] if args.target in planners else float(args.target)
    what = f"{args.fraction:g} x {args.target}" if args.target in planners else "given"
    print(
        f"held-out sets: {args.sets} (seed {HELD_OUT_SEED}); planners' sum-rate on them: "
        + ", ".join(f"{k} {v:.1f}" for k, v in planners.items())
        + f"; target {target:.1f} ({what})"
    )
    print(
        f"each run capped at {args.max_minutes:g} min from its launch; snapshots every {args.snapshot_every_s:g} s"
        + (f"; scored on the mean of {args.smooth} consecutive snapshots" if args.smooth > 1 else ""),
        flush=True,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    if args.set:
        print("settings changed from deploy/local.toml: " + ", ".join(args.set))
    plan = ([] if args.no_single else [("single", 0)]) + [("up", n) for n in sorted(args.actors, reverse=True)]
    records = []
    for seed in args.seeds:
        for kind, n in plan:
            path = args.out / f"{kind}{n if kind == 'up' else ''}-s{seed}.json"
            if args.score_only:
                if not path.exists():
                    print(f"{path.name}: missing (run without --score-only first)")
                    continue
                record = json.loads(path.read_text())
                if args.greedy_net is not None:  # the same runs' snapshots, rolled out by the other network
                    run = {**record, "folder": args.out / record["name"]}
                    record["curve"] = curve(run, room, sets, args.greedy_net)
                records.append(record)
                continue
            run = run_one(kind, seed, n, args, args.out)
            record = {k: run[k] for k in ("name", "kind", "actors", "seed", "wall_s", "exit", "launched", "inserts")}
            record["curve"] = curve(run, room, sets, args.greedy_net)
            path.write_text(json.dumps(record, indent=1))
            records.append(record)
            best = max((p["sum_rate"] for p in record["curve"]), default=float("nan"))
            last = record["curve"][-1]["sum_rate"] if record["curve"] else float("nan")
            print(
                f"{record['name']:>10}: exit {record['exit']}, wall {record['wall_s']:6.1f} s, "
                f"{len(record['curve'])} snapshots, sum-rate best {best:.1f}, last {last:.1f}",
                flush=True,
            )
    cap = args.max_minutes * 60
    fractions = sorted({*args.also, args.fraction})
    base = planners.get(args.target)
    medians: dict[tuple[float, str], float] = {}
    for fraction in fractions:
        target = fraction * base if base is not None else float(args.target)
        print(f"\ntarget {target:.1f} ({fraction:g} x {args.target})" if base is not None else f"\ntarget {target:.1f}")
        print(f"{'config':>8} {'reached':>8} {'median s':>9} {'range s':>15} {'updates':>9} {'transitions':>12}")
        for kind, n in plan:
            label = "single" if kind == "single" else f"up {n}"
            hits = [at_target(r, target, cap, args.smooth) for r in records if r["kind"] == kind and r["actors"] == n]
            if not hits:
                continue
            secs = [h["seconds"] for h in hits]
            med = statistics.median(secs)
            medians[(fraction, label)] = med
            reached = [h for h in hits if h["reached"]]
            upd = statistics.median([h["updates"] for h in reached]) if reached else float("nan")
            tr = statistics.median([h["transitions"] for h in reached]) if reached else float("nan")
            mark = "" if len(reached) == len(hits) else ">="
            print(
                f"{label:>8} {len(reached):>5}/{len(hits):<2} {mark:>2}{med:>7.1f} {min(secs):>7.1f}-{max(secs):<7.1f} "
                f"{upd:>9.0f} {tr:>12.0f}"
            )
        for n in sorted(args.actors):
            if (fraction, f"up {n}") in medians and (fraction, "single") in medians:
                print(
                    f"time-to-target up {n}/single: {medians[(fraction, f'up {n}')] / medians[(fraction, 'single')]:.2f}"
                )
    where_time_goes(records, plan, args.fraction * base if base is not None else float(args.target), cap, args.smooth)
    print(
        f"\n(a run that never reaches the target counts as the cap, {cap:.0f} s: a median marked >= is a lower bound)"
    )
    n = max(args.actors)
    if (args.fraction, f"up {n}") in medians and (args.fraction, "single") in medians:
        print(
            f"time-to-target up/single: {medians[(args.fraction, f'up {n}')] / medians[(args.fraction, 'single')]:.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
