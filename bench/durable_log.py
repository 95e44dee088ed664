"""What at-least-once costs: `risnoma up` with the replay's write-ahead log on and off, side by side.

    python bench/durable_log.py [--seconds 60] [--rounds 2] [--actors 2]

Each round runs the same system (`deploy/local.toml`, no predictor) twice, the log on
(`[replay] durable_log = true`, the default: every batch fsynced before it is acknowledged) and
off (acknowledged once inserted, in memory), in alternating order. Reports, over each run's
budget window (from when every actor produces), learner updates/s and transitions/s into the
replay, the log's bytes written, and the ratios on/off of the medians; the last line reads
`durable log on/off updates: R` (the issue's goal is >= 0.9).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import tempfile
import time
import tomllib
from pathlib import Path

import tomli_w

from risnoma.deploy.up_config import up_command

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "local.toml"


def run(durable: bool, seconds: float, actors: int, out: Path) -> dict[str, float]:
    data = tomllib.loads(DEPLOY.read_text())
    data.setdefault("replay", {})["durable_log"] = durable
    config = out / f"system-{'on' if durable else 'off'}.toml"
    config.write_bytes(tomli_w.dumps(data).encode())
    name = f"log{'on' if durable else 'off'}-{int(time.time() * 1000) % 10**8}"
    cmd = up_command(
        config, name, out / name, "--actors", str(actors), "--minutes", str(seconds / 60), "--no-predictor", "--no-view"
    )
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    summary = json.loads((out / name / "summary.json").read_text())
    b = summary["budget"]
    start, end, t = b["at_start"], b["at_end"], max(b["seconds"], 1e-9)
    status = json.loads(sorted((out / name / "status").glob("replay-0.*.json"))[-1].read_text())["counters"]
    return {
        "updates_per_s": (end["updates"] - start["updates"]) / t,
        "transitions_per_s": (end["received"] - start["received"]) / t,
        "lost": summary["transitions"]["lost"],
        "log_mb_at_stop": status.get("log_bytes", 0) / 1e6,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--actors", type=int, default=2)
    args = p.parse_args()
    rows: dict[bool, list[dict[str, float]]] = {True: [], False: []}
    with tempfile.TemporaryDirectory(prefix="risnoma-bench-log-") as tmp:
        for r in range(args.rounds):
            for durable in (True, False) if r % 2 == 0 else (False, True):
                row = run(durable, args.seconds, args.actors, Path(tmp))
                rows[durable].append(row)
                print(
                    f"round {r + 1}, log {'on ' if durable else 'off'}: {row['updates_per_s']:.1f} updates/s, "
                    f"{row['transitions_per_s']:.0f} transitions/s, lost {row['lost']}",
                    flush=True,
                )
    med = {d: {k: statistics.median(x[k] for x in rows[d]) for k in rows[d][0]} for d in rows}
    print(f"\n{'':>8} {'updates/s':>10} {'transitions/s':>14}")
    for d, label in ((False, "log off"), (True, "log on")):
        print(f"{label:>8} {med[d]['updates_per_s']:>10.1f} {med[d]['transitions_per_s']:>14.0f}")
    print(f"durable log on/off transitions: {med[True]['transitions_per_s'] / med[False]['transitions_per_s']:.2f}")
    print(f"durable log on/off updates: {med[True]['updates_per_s'] / med[False]['updates_per_s']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
