"""The paper's Fig. "Elements" and Fig. "Trajectory_order": trajectory sum-rate against the number of
RIS elements K, for the eight schemes of room.md section 5 (or the three NOMA decoding orders).

    python experiments/elements.py [--elements 10 20 30 40] [--episodes 4] [--policy shortest]
                                   [--vary scheme|order] [--out experiments/out]

Every point rolls out one policy on the same endpoint sets: `shortest` (geodesic paths, each
step's phases and powers by exhaustive search or coordinate ascent) needs no training, so the
figure shows what the channel, the RIS and NOMA give a good planner (the learned policy's numbers
for one K come from `risnoma evaluate --policy all`). Writes `elements-<vary>.csv`, `.json` and
`.png`.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from risnoma.actors.room import POLICIES, endpoint_sets, mean_report, run_episodes  # noqa: E402
from risnoma.policy.room_config import SCHEMES, RoomConfig

ORDERS = ("optimal", "random", "fixed")


def points(vary: str) -> list[tuple[str, dict]]:
    """(label, RoomConfig overrides) of every curve."""
    if vary == "order":
        return [(f"RIS-NOMA, {o} order", {"order": o}) for o in ORDERS]
    return [(name, {"scheme": name}) for name in SCHEMES]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--elements", type=int, nargs="+", default=[10, 20, 30, 40], help="values of K (multiples of 5)")
    p.add_argument("--episodes", type=int, default=4, help="endpoint sets per point (the same for every point)")
    p.add_argument("--seed", type=int, default=7, help="seed of the endpoint sets")
    p.add_argument("--policy", choices=sorted(POLICIES), default="shortest", help="policy to roll out")
    p.add_argument("--vary", choices=("scheme", "order"), default="scheme", help="curves: schemes or decoding orders")
    p.add_argument("--out", type=Path, default=Path("experiments/out"), help="output folder")
    args = p.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    sets = endpoint_sets(RoomConfig(), args.episodes, args.seed)
    rows = []
    for label, overrides in points(args.vary):
        for k in args.elements:
            config = RoomConfig(elements=k, **overrides)
            started = time.perf_counter()
            mean = mean_report(run_episodes(config, POLICIES[args.policy](config), sets, seed=args.seed))
            rows.append(
                {
                    "curve": label,
                    "elements": k,
                    "sum_rate": mean["sum_rate"],
                    "path_length": sum(mean["path_length"]),
                    "arrived": mean["arrived"],
                    "qos_violations": mean["qos_violations"],
                }
            )
            print(
                f"{label:<28} K={k:>3}: sum-rate {mean['sum_rate']:8.2f}  total path "
                f"{sum(mean['path_length']):6.2f} m  ({time.perf_counter() - started:.0f} s)",
                flush=True,
            )
    name = f"elements-{args.vary}"
    with open(args.out / f"{name}.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    (args.out / f"{name}.json").write_text(
        json.dumps(
            {"policy": args.policy, "episodes": args.episodes, "endpoints": sets.tolist(), "rows": rows}, indent=2
        )
    )
    fig, ax = plt.subplots(figsize=(7.5, 5), constrained_layout=True)
    for label, _ in points(args.vary):
        curve = [r for r in rows if r["curve"] == label]
        ax.plot([r["elements"] for r in curve], [r["sum_rate"] for r in curve], marker="o", label=label)
    ax.set_xlabel("number of RIS elements K")
    ax.set_ylabel("trajectory sum-rate (bit/s/Hz)")
    ax.set_title(f"{args.policy} policy, mean of {args.episodes} endpoint sets")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(args.out / f"{name}.png", dpi=130)
    print(f"wrote {args.out / name}.csv, .json and .png")


if __name__ == "__main__":
    main()
