"""How good is the learned policy? `risnoma up` and `risnoma train` on the same wall time, beside
the planners and the upper bound, on endpoint sets the run trained on and on sets it never saw.

    python bench/learning_quality.py [--quick | --full] [--seeds 1 2 3] [--minutes 10] [--modes up train]
                                     [--set SECTION.KEY=VALUE ...] [--tag NAME] [--sets 30] [--score-only]

Each point is one real command line on deploy/local.toml (with --set applied), seeded: `risnoma
up --actors 2 --minutes M` (router, replay, learner, predictor, two actors; the actors train on
uniform endpoints, or on the predictor's candidate sets in the share `[actor] uniform_share` leaves
them) or `risnoma train` stopped (SIGINT, a clean
stop that writes its checkpoint) M minutes after its launch. The checkpoint is then rolled out
greedily on three kinds of endpoint sets:

  trained   the predictor's candidate sets `up` serves (Algorithm 2's setting: `up`'s own
            endpoints.json, the sets its optimal pair is picked from; trained on where
            `[actor] uniform_share` < 1; `train` trains on uniform sets unless --set
            train.endpoints=FILE, and is scored on the default predictor's sets, seed 0)
  heldout   candidate sets of a predictor fitted with another seed (same distribution, never
            trained on)
  uniform   uniform sets drawn with a seed no run trains or evaluates on

and every planner (rate-aware, shortest, greedy, random) and the upper bound on the same sets
(computed once per room and set, cached under <out>/sets/). Default: K = 20, 10 minutes, 3 seeds
of each trainer; --quick: one seed, 3 minutes (to try a change); --full: K = 20 and 50, 30
minutes. Each point is written as it finishes (<out>/<tag>/<point>.json); run again with the same
arguments and finished points are skipped, so the hour it takes can run in the background and
resume after a stop. --score-only prints the table from what is there.

Tuning: `--set SECTION.KEY=VALUE` changes deploy/local.toml for every run ([actor], [learner],
[room], [replay] ...); `--set train.FLAG=VALUE` passes `--FLAG VALUE` to `risnoma train` only.
Name each configuration with --tag (its points live apart).

Prints per trainer and set kind the mean and spread (standard deviation of the seeds' means) of
the learned sum-rate beside the planners', the ratios learned / rate-aware and learned /
shortest, arrival and QoS; its last line reads `learned / rate-aware: R` for `up` on the held-out
candidate sets at K = 20 (mean of the seeds).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import sys
from pathlib import Path

from _harness import ROOT, override, run_capped, stop_on_signals, train_command, write_config

RESULTS = ROOT / "bench" / "results" / "learning_quality"
RUNS = ROOT / "runs" / "learning_quality"
UNIFORM_SEED = 987_654
HELDOUT_PREDICTOR_SEED = 1  # `up`'s predictor fits with seed 0 (the [predictor] table's default)
PLANNERS = ("rate-aware", "shortest", "greedy", "random")
KINDS = ("trained", "heldout", "uniform")
TRAIN_FRAMES_PER_MINUTE = 40_000  # more than `train` makes here: the wall cap stops it, the schedules
# anneal over these frames (eps over the first 0.4 of them)


def _sha(obj: object) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:12]


def predictor_sets(seed: int, out: Path) -> Path:
    """The candidate sets of `risnoma predictor --seed S --no-serve` (fitted once, kept)."""
    path = out / "sets" / f"candidates-seed{seed}.json"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        print(f"fitting the predictor with seed {seed} for its candidate sets ...", flush=True)
        cmd = [
            sys.executable,
            "-m",
            "risnoma.deploy.cli",
            "predictor",
            "--no-serve",
            "--seed",
            str(seed),
            "--out",
            str(path.with_suffix(".tmp")),
        ]
        with open(out / "sets" / f"predictor-seed{seed}.log", "w") as log:
            code, _ = run_capped(cmd, log, cap_s=600)
        if code != 0:
            raise SystemExit(f"the predictor (seed {seed}) failed: see {log.name}")
        path.with_suffix(".tmp").rename(path)
    return path


def baselines(room, sets, out: Path) -> dict:  # type: ignore[no-untyped-def]
    """Every planner's mean sum-rate, arrival and QoS on `sets` and the upper bound (cached by room
    and sets: the planners are deterministic)."""
    import dataclasses

    import numpy as np

    from risnoma.actors.room.bound import trajectory_upper_bound
    from risnoma.learner.evaluate import evaluate_policy, summarise

    physics = {k: v for k, v in dataclasses.asdict(room).items() if k != "observation"}  # planners observe nothing
    key = _sha([physics, np.asarray(sets).round(4).tolist()])
    path = out / "sets" / f"baselines-{key}.json"
    if path.exists():
        return json.loads(path.read_text())
    doc: dict = {}
    for name in PLANNERS:
        doc[name] = _scores(summarise(evaluate_policy(room, name, sets)))
    doc["upper bound"] = {"sum_rate": float(np.mean(trajectory_upper_bound(room, sets)))}
    path.write_text(json.dumps(doc, indent=1))
    return doc


def _scores(summary: dict) -> dict:
    m = summary["mean"]
    return {
        "sum_rate": m["sum_rate"],
        "arrived": m["arrived"],
        "qos_violations": m["qos_violations"],
        "refused": m["refused"],
        "per_episode": [e["sum_rate"] for e in summary["episodes"]],
    }


def endpoint_kinds(mode: str, folder: Path, out: Path, n: int, train_endpoints: str | None):  # type: ignore[no-untyped-def]
    """{kind: (sets [S, X, 4], where they came from)} for one finished run."""
    from risnoma.actors.room import RoomEnv
    from risnoma.learner.evaluate import load_endpoint_file
    from risnoma.policy.room_config import RoomConfig

    default = predictor_sets(0, out)
    trained = folder / "endpoints.json" if mode == "up" else Path(train_endpoints or default)
    if not trained.exists():  # the run's predictor did not publish: say so, score on the default's
        print(f"  {trained} missing: scoring 'trained' on {default.name}", flush=True)
        trained = default
    heldout = predictor_sets(HELDOUT_PREDICTOR_SEED, out)
    uniform = RoomEnv(RoomConfig(), batch_size=[1], seed=UNIFORM_SEED).draw_endpoint_sets(max(10, 2 * n // 3))
    return {
        "trained": (load_endpoint_file(trained)[:n], str(trained)),
        "heldout": (load_endpoint_file(heldout)[:n], str(heldout)),
        "uniform": (uniform, f"uniform seed {UNIFORM_SEED}"),
    }


def run_point(mode: str, seed: int, k: int, minutes: float, args: argparse.Namespace, tag_dir: Path) -> dict:
    """Train one configuration, roll it out on every kind of sets, return the point's record."""
    name = f"{mode}-K{k}-{minutes:g}min-s{seed}"
    folder = RUNS / args.tag / name
    room_settings = [s for s in args.set if not s.startswith("train.")]
    flags: list[str] = []
    for s in args.set:
        if s.startswith("train."):
            key, _, value = s[len("train.") :].partition("=")
            flags += [f"--{key.replace('_', '-')}", value]
    config = write_config(
        tag_dir / f"system-{name}.toml",
        room_settings,
        {"room": {"elements": k}, "learner_service": {"seed": seed}, "actor": {"seed": seed}},
    )
    log_path = tag_dir / f"{name}.log"
    print(f"{name}: training {minutes:g} min ...", flush=True)
    with open(log_path, "w") as log:
        if mode == "up":
            from risnoma.deploy.up_config import up_command

            cmd = up_command(
                config, f"lq-{name}-{os.getpid()}", folder, "--actors", "2", "--minutes", str(minutes), "--no-view"
            )
            code, wall = run_capped(cmd, log, cap_s=minutes * 60 + 900)
        else:
            cmd = train_command(config, seed, int(TRAIN_FRAMES_PER_MINUTE * minutes), folder, *flags)
            code, wall = run_capped(cmd, log, cap_s=minutes * 60)
            code = 0 if code in (0, -2, 130) else code  # stopped by the cap: a clean stop
    record = {
        "name": name,
        "mode": mode,
        "seed": seed,
        "K": k,
        "minutes": minutes,
        "settings": args.set,
        "exit": code,
        "wall_s": round(wall, 1),
        "log": str(log_path),
    }
    if mode == "up":
        try:
            summary = json.loads((folder / "summary.json").read_text())
            record.update(
                ok=summary["ok"],
                updates=summary["learner"]["updates"],
                transitions=summary.get("transitions", {}).get("received"),
            )
        except (OSError, ValueError, KeyError) as exc:
            record.update(ok=False, problem=f"no summary: {exc}")
    else:
        state = (
            json.loads((folder / "checkpoint" / "state.json").read_text())
            if (folder / "checkpoint" / "state.json").exists()
            else {}
        )
        record.update(
            ok=code == 0 and bool(state),
            updates=state.get("counters", {}).get("updates"),
            transitions=state.get("counters", {}).get("frames"),
        )
    record["scores"] = score(folder, mode, args, tag_dir.parent)
    return record


def score(folder: Path, mode: str, args: argparse.Namespace, out: Path) -> dict:
    """The learned policy and the baselines on every kind of sets."""
    from risnoma.learner.checkpoint import load_checkpoint
    from risnoma.learner.evaluate import evaluate_policy, room_of_checkpoint, summarise

    checkpoint = folder / "checkpoint"
    if not checkpoint.is_dir():
        return {"problem": f"no checkpoint in {folder}"}
    room = room_of_checkpoint(checkpoint)
    learner, _ = load_checkpoint(checkpoint)
    train_endpoints = next((s.partition("=")[2] for s in args.set if s.startswith("train.endpoints=")), None)
    scores: dict = {}
    for kind, (sets, source) in endpoint_kinds(mode, folder, out, args.sets, train_endpoints).items():
        scores[kind] = {
            "source": source,
            "sets": len(sets),
            "learned": _scores(summarise(evaluate_policy(room, "learned", sets, learner))),
            **baselines(room, sets, out),
        }
        if kind == "heldout" and args.diagnose > 0:  # where the rate is lost (learner.diagnose)
            from risnoma.learner.diagnose import diagnose

            doc = diagnose(room, learner, sets[: args.diagnose])
            scores["diagnosis"] = {
                k: doc[k]
                for k in (
                    "learned",
                    "learned_moves_best_allocation",
                    "planner_moves_learned_allocation",
                    "rate_aware",
                    "allocation_gap",
                    "path_gap",
                    "q_vs_return",
                )
            }
    return scores


def _fmt(values: list[float], digits: int = 1) -> str:
    """Mean ± the standard deviation of `values` (0 for one value)."""
    spread = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.fmean(values):.{digits}f} ±{spread:.{digits}f}"


def report(records: list[dict]) -> float | None:
    """The table; returns `up`'s learned / rate-aware on the held-out sets at K = 20 (None if absent)."""
    headline = None
    print(
        f"\n{'trainer':>7} {'K':>3} {'min':>4} {'sets':>8} {'n':>2} {'learned':>14} {'rate-aware':>10} {'shortest':>8} "
        f"{'greedy':>7} {'random':>7} {'bound':>6} {'/rate-aware':>12} {'/shortest':>9} {'arrived':>7} {'QoS':>6}"
    )
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault((r["mode"], r["K"], r["minutes"]), []).append(r)
    for (mode, k, minutes), recs in sorted(groups.items()):
        for kind in KINDS:
            rows = [r["scores"][kind] for r in recs if kind in r.get("scores", {})]
            if not rows:
                continue
            learned = [row["learned"]["sum_rate"] for row in rows]
            ratio = [row["learned"]["sum_rate"] / row["rate-aware"]["sum_rate"] for row in rows]
            short = [row["learned"]["sum_rate"] / row["shortest"]["sum_rate"] for row in rows]
            base = {p: statistics.fmean(row[p]["sum_rate"] for row in rows) for p in (*PLANNERS, "upper bound")}
            arrived = statistics.fmean(row["learned"]["arrived"] for row in rows)
            qos = statistics.fmean(row["learned"]["qos_violations"] for row in rows)
            print(
                f"{mode:>7} {k:>3} {minutes:>4g} {kind:>8} {len(rows):>2} {_fmt(learned):>14} {base['rate-aware']:>10.1f} "
                f"{base['shortest']:>8.1f} {base['greedy']:>7.1f} {base['random']:>7.1f} {base['upper bound']:>6.0f} "
                f"{_fmt(ratio, 3):>12} {statistics.fmean(short):>9.2f} {arrived:>7.2f} {qos:>6.1f}"
            )
            if mode == "up" and k == 20 and kind == "heldout" and (headline is None or minutes >= headline[0]):
                headline = (minutes, statistics.fmean(ratio))
        diag = [r["scores"]["diagnosis"] for r in recs if "diagnosis" in r.get("scores", {})]
        if diag:
            mean = {
                k: statistics.fmean(d[k] for d in diag)
                for k in ("learned", "learned_moves_best_allocation", "planner_moves_learned_allocation", "rate_aware")
            }
            print(
                f"{'':>7} where the rate is lost (held-out, first sets): learned {mean['learned']:.1f}, its moves + best "
                f"allocation {mean['learned_moves_best_allocation']:.1f}, planner moves + its allocation "
                f"{mean['planner_moves_learned_allocation']:.1f}, rate-aware {mean['rate_aware']:.1f}"
            )
        bad = [r["name"] for r in recs if not r.get("ok")]
        if bad:
            print(f"{'':>7} failed runs (exit non-zero, restarts or no checkpoint): {', '.join(bad)}")
    print("(learned: mean ± standard deviation of the seeds' means; /rate-aware likewise, of the per-seed ratios)")
    return None if headline is None else headline[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="one seed, 3 minutes (to try a change)")
    p.add_argument("--full", action="store_true", help="K = 20 and 50, 30-minute budgets")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="default 1 2 3 (--quick: 1)")
    p.add_argument(
        "--minutes", type=float, default=None, help="wall budget of each run (default 10; --quick 3; --full 30)"
    )
    p.add_argument("--elements", type=int, nargs="+", default=None, help="RIS elements K (default 20; --full: 20 50)")
    p.add_argument("--modes", nargs="+", choices=["up", "train"], default=["up", "train"])
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="change deploy/local.toml for every run (repeatable); train.FLAG=VALUE: a flag of risnoma train",
    )
    p.add_argument("--tag", default="defaults", help="name of this configuration: its points are kept apart")
    p.add_argument("--sets", type=int, default=30, help="candidate sets per kind (uniform: 2/3 of it)")
    p.add_argument("--out", type=Path, default=RESULTS, help="where points and the cached sets and baselines go")
    p.add_argument(
        "--diagnose",
        type=int,
        default=10,
        metavar="N",
        help="diagnose where the rate is lost on the first N held-out sets (0: skip)",
    )
    p.add_argument("--score-only", action="store_true", help="print the table from the points already there")
    args = p.parse_args()
    if args.quick and args.full:
        p.error("--quick and --full exclude each other")
    seeds = args.seeds or ([1] if args.quick else [1, 2, 3])
    minutes = args.minutes or (3.0 if args.quick else 30.0 if args.full else 10.0)
    elements = args.elements or ([20, 50] if args.full else [20])
    for setting in args.set:
        override({}, setting)  # a malformed --set fails before any run
    stop_on_signals()
    import torch

    torch.set_num_threads(1)
    tag_dir = args.out / args.tag
    tag_dir.mkdir(parents=True, exist_ok=True)
    print(
        f"learning quality [{args.tag}]: {', '.join(args.modes)}; K {elements}; {minutes:g} min; seeds {seeds}"
        + (f"; settings {', '.join(args.set)}" if args.set else ""),
        flush=True,
    )
    records = []
    try:
        for k in elements:
            for seed in seeds:
                for mode in args.modes:
                    path = tag_dir / f"{mode}-K{k}-{minutes:g}min-s{seed}.json"
                    if path.exists():
                        records.append(json.loads(path.read_text()))
                        continue
                    if args.score_only:
                        continue
                    record = run_point(mode, seed, k, minutes, args, tag_dir)
                    path.write_text(json.dumps(record, indent=1))
                    records.append(record)
                    s = record["scores"]
                    print(
                        f"{record['name']}: exit {record['exit']}, ok {record.get('ok')}, {record.get('updates')} updates; "
                        + "; ".join(
                            f"{kind} {s[kind]['learned']['sum_rate']:.1f} / rate-aware {s[kind]['rate-aware']['sum_rate']:.1f}"
                            for kind in KINDS
                            if kind in s
                        ),
                        flush=True,
                    )
    except KeyboardInterrupt:
        print("\ninterrupted: finished points are kept; run again to resume", flush=True)
        return 130
    ratio = report(records)
    if ratio is not None:
        print(f"learned / rate-aware: {ratio:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
