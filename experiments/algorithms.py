"""The paper's Fig. "Performance for D3QN comparing different algorithms": training curves of
D3QN, double DQN, dueling DQN and DQN on the same room, and each trained policy evaluated greedily.

    python experiments/algorithms.py [--algos d3qn double dueling dqn] [--frames 60000]
                                     [--seeds 0] [--eval-episodes 10] [--out experiments/out]

Every algorithm is the same code with one switch (`--algo` of `risnoma train --single-process`),
trained with the same frames, seeds and schedules; the curve is the episode return (the reward
`paper` or `sum_rate`, as configured) against frames, smoothed over a window of episodes. The
evaluation rolls each trained network out greedily on the same fixed endpoint sets, beside the
`shortest` planner. Writes `algorithms.csv` (the curves), `algorithms.json` (the evaluation) and
`algorithms.png`; prints a table. On this 2-core machine one algorithm at 60k frames takes about
80 s.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import time
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from risnoma.actors.room import endpoint_sets, mean_report  # noqa: E402
from risnoma.learner.evaluate import evaluate_policy  # noqa: E402
from risnoma.learner.train import load_room, system_defaults, train  # noqa: E402
from risnoma.policy.config import ALGOS  # noqa: E402

LABELS = {"d3qn": "D$^3$QN", "double": "Double DQN", "dueling": "Dueling DQN", "dqn": "DQN"}


def read_episodes(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frames, return, sum_rate) of every finished training episode in a run's episodes.csv."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols = [np.array([float(r[k]) for r in rows]) for k in ("frames", "return", "sum_rate")]
    return cols[0], cols[1], cols[2]


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to `window` episodes (the first points average what there is)."""
    c = np.cumsum(np.insert(values, 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(0, idx - window)
    return (c[idx] - c[lo]) / (idx - lo)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    p.add_argument("--frames", type=int, default=60_000, help="training frames per algorithm and seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds (curves are averaged)")
    p.add_argument("--envs", type=int, default=16, help="rooms stepped together while training")
    p.add_argument("--eval-episodes", type=int, default=10, help="fixed endpoint sets for the evaluation")
    p.add_argument("--eval-seed", type=int, default=1234)
    p.add_argument("--window", type=int, default=50, help="episodes in the smoothing window")
    p.add_argument("--out", type=Path, default=Path("experiments/out"))
    args = p.parse_args()
    if args.frames <= 0 or args.eval_episodes <= 0 or args.window <= 0:
        p.error("--frames, --eval-episodes and --window must be positive")

    defaults = system_defaults()  # deploy/local.toml's [learner] and [replay], as `risnoma train` alone
    room = load_room(defaults.config, None)  # and its [room] (the observation those networks read)
    args.out.mkdir(parents=True, exist_ok=True)
    sets = endpoint_sets(room, args.eval_episodes, seed=args.eval_seed)
    console = Console()
    grid = np.linspace(0, args.frames, 61)[1:]
    curves: dict[str, np.ndarray] = {}
    results: dict[str, dict] = {}
    for algo in args.algos:
        per_seed, evals, t0 = [], [], time.monotonic()
        for seed in args.seeds:
            cfg = dataclasses.replace(
                defaults,
                learner=dataclasses.replace(defaults.learner, algo=algo),
                frames=args.frames,
                envs=args.envs,
                seed=seed,
                out=args.out / "algorithms" / f"{algo}-seed{seed}",
                progress=False,
                eval_episodes=0,
            )
            console.print(f"[bold]{algo}[/] seed {seed}: training {args.frames:,} frames ...")
            result = train(cfg, room)
            frames, returns, _ = read_episodes(result.out / "episodes.csv")
            # The smoothed return at each grid point: the last finished episode at or before it.
            sm = smooth(returns, args.window)
            at = np.searchsorted(frames, grid, side="right") - 1
            per_seed.append(np.where(at >= 0, sm[np.maximum(at, 0)], np.nan))
            evals += evaluate_policy(room, "learned", sets, learner=result.learner)
        with warnings.catch_warnings():  # grid points before any seed's first episode stay NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            curves[algo] = np.nanmean(np.stack(per_seed), axis=0)
        last = float(curves[algo][-1])
        results[algo] = {
            **mean_report(evals),
            "train_s": round(time.monotonic() - t0, 1),
            "final_smoothed_return": last if np.isfinite(last) else None,
        }
    results["shortest"] = {
        **mean_report(evaluate_policy(room, "shortest", sets)),
        "train_s": 0.0,
        "final_smoothed_return": None,
    }

    with open(args.out / "algorithms.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frames", *args.algos])
        for i, fr in enumerate(grid):
            w.writerow([int(fr), *[f"{curves[a][i]:.4f}" for a in args.algos]])
    meta = {
        "frames": args.frames,
        "seeds": args.seeds,
        "envs": args.envs,
        "eval_episodes": args.eval_episodes,
        "eval_seed": args.eval_seed,
        "reward": room.reward,
        "scheme": room.scheme,
        "results": results,
    }
    (args.out / "algorithms.json").write_text(json.dumps(meta, indent=2))

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.5), gridspec_kw={"width_ratios": [2, 1]})
    for algo in args.algos:
        ax.plot(grid, curves[algo], lw=2, label=LABELS[algo])
    ax.set_xlabel("training frames (room steps)")
    ax.set_ylabel(f"episode return, mean of last {args.window} episodes")
    ax.set_title(f"training ({room.scheme}, reward '{room.reward}', {len(args.seeds)} seed(s))")
    ax.grid(alpha=0.3)
    ax.legend()
    names = [*args.algos, "shortest"]
    bars = bx.bar(
        [LABELS.get(n, n) for n in names],
        [results[n]["sum_rate"] for n in names],
        color=[f"C{i}" for i in range(len(args.algos))] + ["0.6"],
    )
    bx.bar_label(bars, fmt="%.1f", fontsize=8)
    bx.set_ylabel("trajectory sum-rate (bit/s/Hz)")
    bx.set_title(f"greedy evaluation, {args.eval_episodes} endpoint sets")
    bx.tick_params(axis="x", labelrotation=30)
    fig.tight_layout()
    fig.savefig(args.out / "algorithms.png", dpi=110)
    plt.close(fig)

    table = Table(title="algorithms: greedy evaluation on the same endpoint sets")
    for col in ("", "sum-rate", "steps", "arrived", "QoS viol.", "refused", "train s"):
        table.add_column(col, justify="right" if col else "left")
    for n in names:
        r = results[n]
        table.add_row(
            LABELS.get(n, n).replace("$^3$", "3"),
            f"{r['sum_rate']:.1f}",
            f"{r['steps']:.1f}",
            f"{100 * r['arrived']:.0f}%",
            f"{r['qos_violations']:.1f}",
            f"{r['refused']:.1f}",
            f"{r['train_s']:.0f}",
        )
    console.print(table)
    console.print(f"wrote {args.out / 'algorithms.csv'}, {args.out / 'algorithms.json'}, {args.out / 'algorithms.png'}")


if __name__ == "__main__":
    main()
