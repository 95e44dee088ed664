"""The figures and REPORT.md of `risnoma reproduce`, drawn from the points it ran (never re-run here).

Each figure is a PNG with the CSV of its points beside it; REPORT.md shows every figure, our
numbers beside the paper's, and a verdict for each claim of the paper that the points can check.
Figures whose points are missing (a smaller profile, a failed point) are left out and REPORT.md
says which.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Sequence
from itertools import pairwise
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402

from risnoma.experiments.points import ORDERS, PLANNERS, Point  # noqa: E402

LABELS = {"d3qn": "D3QN", "double": "Double DQN", "dueling": "Dueling DQN", "dqn": "DQN"}
PAPER_CONVERGENCE = {"d3qn": 618, "double": 689, "dueling": 723}
SMOOTH = 50  # episodes in the smoothing window of the convergence curves
K_SHOW = 30  # the paper's trajectory figures are at K = 30


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    if not rows:
        return
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def _save(fig: Any, path: Path) -> None:
    """Lay out, write (PNG, 110 dpi) and close one figure."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to `window` episodes."""
    c = np.cumsum(np.insert(values, 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(0, idx - window)
    return (c[idx] - c[lo]) / (idx - lo)


def convergence_episode(returns: np.ndarray, window: int = SMOOTH, share: float = 0.9) -> int | None:
    """Episodes to convergence: the first episode at which the trailing-`window` mean return reaches
    start + `share` x (final - start), where start is the first window's mean and final the mean of
    the last 10% of episodes (at least `window`). None: no improvement, or too few episodes.
    (Requiring it to stay there to the end would count every later dip of a noisy plateau.)"""
    if len(returns) < 2 * window:
        return None
    curve = _smooth(returns, window)
    start, final = float(np.mean(returns[:window])), float(np.mean(returns[-max(window, len(returns) // 10) :]))
    if final <= start:
        return None
    reached = np.nonzero(curve >= start + share * (final - start))[0]
    return int(reached[0] + 1) if len(reached) else None  # episodes are numbered from 1


def _t95(n: int) -> float:
    """Two-sided 95% Student-t quantile for n samples (1.96 from 30 on)."""
    if n < 2:
        return float("nan")
    from scipy.stats import t

    return float(t.ppf(0.975, n - 1))


def _mean_ci(values: Sequence[float | None]) -> tuple[float, float]:
    """Mean and 95% half-width of the values given (None ones, e.g. a run that never converged, left out)."""
    arr = np.asarray([v for v in values if v is not None], dtype=float)
    if len(arr) == 0:
        return float("nan"), float("nan")
    half = _t95(len(arr)) * arr.std(ddof=1) / math.sqrt(len(arr)) if len(arr) > 1 else float("nan")
    return float(arr.mean()), half


class Points:
    """The records of one reproduction, looked up by what they measured."""

    def __init__(self, out: Path, points: list[Point]) -> None:
        from risnoma.experiments.store import Store

        store = Store(out)
        self.out = out
        self.records = {p.id: r for p in points if (r := store.get(p)) is not None}
        self.missing = [p.id for p in points if p.id not in self.records]
        self.points = points

    def of(self, kind: str, **match: Any) -> list[dict[str, Any]]:
        return [
            r
            for p in self.points
            if p.kind == kind
            and (r := self.records.get(p.id)) is not None
            and all(p.params.get(k) == v for k, v in match.items())
        ]

    def one(self, kind: str, **match: Any) -> dict[str, Any] | None:
        found = self.of(kind, **match)
        return found[0] if found else None


def _fig_prediction(pts: Points, out: Path) -> tuple[list[dict], str | None]:
    rows = [
        {
            "generator": r["params"]["generator"],
            "n": r["params"]["n"],
            "seeds": r["result"]["seeds"],
            **{f"{m}_rmse": r["result"][m]["rmse"] for m in ("lstm", "arima", "fusion_critic", "last_value")},
            **{f"{m}_std": r["result"][m]["rmse_std"] for m in ("lstm", "arima", "fusion_critic")},
        }
        for r in pts.of("prediction")
    ]
    if not rows:
        return rows, None
    _write_csv(out / "prediction.csv", rows)
    generators = sorted({r["generator"] for r in rows})
    fig, axes = plt.subplots(1, len(generators) + 1, figsize=(5.2 * (len(generators) + 1), 4), squeeze=False)
    for ax, g in zip(axes[0][:-1], generators, strict=True):  # the last axes: the candidate rooms
        sub = sorted((r for r in rows if r["generator"] == g), key=lambda r: r["n"])
        ns = [r["n"] for r in sub]
        for m, label in (("lstm", "LSTM"), ("arima", "ARIMA"), ("fusion_critic", "LSTM-ARIMA (CRITIC)")):
            ax.errorbar(
                ns, [r[f"{m}_rmse"] for r in sub], yerr=[r[f"{m}_std"] for r in sub], fmt="-o", capsize=3, label=label
            )
        ax.plot(ns, [r["last_value_rmse"] for r in sub], "k--", lw=1, label="last value (naive)")
        ax.set(title=f"{g} histories", xlabel="unit N", ylabel="test RMSE (normalised)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    ax = axes[0][-1]
    cand = pts.out / "candidates.json"
    if cand.exists():
        from risnoma.actors.room.plots import draw_room
        from risnoma.policy.room_config import RoomConfig

        sets = np.asarray(json.loads(cand.read_text())["sets"])
        room = RoomConfig()
        draw_room(ax, room)
        ax.scatter(sets[:, :, 0].ravel(), sets[:, :, 1].ravel(), s=8, c="tab:green", label="predicted starts", zorder=7)
        ax.scatter(sets[:, :, 2].ravel(), sets[:, :, 3].ravel(), s=8, c="tab:red", label="predicted goals", zorder=7)
        ax.set(
            xlim=(-0.2, room.room_x + 0.2),
            ylim=(-0.2, room.room_y + 0.2),
            aspect="equal",
            title=f"the {len(sets)} predicted endpoint sets",
            xlabel="x (m)",
            ylabel="y (m)",
        )
        ax.legend(fontsize=7, loc="center left")
    _save(fig, out / "prediction.png")
    return rows, "prediction.png"


def _fig_convergence(pts: Points, out: Path) -> tuple[dict[str, Any], str | None]:
    from risnoma.experiments.store import K_DEFAULT

    result: dict[str, Any] = {}
    fig, ax = plt.subplots(figsize=(8, 4.8))
    rows: list[dict[str, Any]] = []
    for algo, label in LABELS.items():
        runs = pts.of("train", algo=algo, elements=K_DEFAULT)
        if not runs:
            continue
        curves = [np.asarray(r["result"]["curve"]["return"]) for r in runs]
        length = min(len(c) for c in curves)
        stack = np.stack([_smooth(c[:length], SMOOTH) for c in curves])
        mean = stack.mean(0)
        half = _t95(len(curves)) * stack.std(0, ddof=1) / math.sqrt(len(curves)) if len(curves) > 1 else None
        episodes = np.arange(1, length + 1)
        ax.plot(episodes, mean, lw=1.8, label=f"{label} ({len(curves)} seed{'s' if len(curves) > 1 else ''})")
        if half is not None:
            ax.fill_between(episodes, mean - half, mean + half, alpha=0.2)
        conv = [convergence_episode(c) for c in curves]
        c_mean, c_half = _mean_ci(conv)
        evals = [r["result"]["learned"]["sum_rate"] for r in runs]
        e_mean, e_half = _mean_ci(evals)
        result[algo] = {
            "seeds": [r["params"]["seed"] for r in runs],
            "convergence_episodes": conv,
            "convergence_mean": c_mean,
            "convergence_ci95": c_half,
            "episodes": length,
            "final_return": float(mean[-1]),
            "eval_sum_rate": evals,
            "eval_mean": e_mean,
            "eval_ci95": e_half,
            "train_s": [r["result"]["train_s"] for r in runs],
            "paper": PAPER_CONVERGENCE.get(algo),
        }
        if np.isfinite(c_mean):
            ax.axvline(c_mean, color=ax.lines[-1].get_color(), ls=":", lw=1)
        for i in range(0, length, 10):
            rows.append(
                {
                    "algo": algo,
                    "episode": i + 1,
                    "mean": round(float(mean[i]), 4),
                    "ci95": round(float(half[i]), 4) if half is not None else "",
                }
            )
    if not result:
        plt.close(fig)
        return result, None
    ax.set(
        xlabel="episode",
        ylabel=f"episode return, trailing mean of {SMOOTH}",
        title=f"convergence at K = {K_DEFAULT}: mean and 95% interval over seeds (dotted: episodes to convergence)",
    )
    ax.title.set_fontsize(9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, out / "convergence.png")
    _write_csv(out / "convergence.csv", rows)
    (out / "convergence.json").write_text(json.dumps(result, indent=1))
    return result, "convergence.png"


def _k_rows(pts: Points) -> list[dict[str, Any]]:
    """One row per (scheme, K, order, policy): planners, learned by `up`, learned per algorithm."""
    rows = []
    for r in pts.of("planners"):
        p = r["params"]
        for name in (*PLANNERS, "bound"):
            m = r["result"][name]
            rows.append(
                {
                    "scheme": p["scheme"],
                    "elements": p["elements"],
                    "order": p["order"],
                    "policy": name,
                    "sum_rate": m["sum_rate"],
                    "total_path_length": m.get("total_path_length"),
                    "arrived": m.get("arrived"),
                    "qos_violations": m.get("qos_violations"),
                }
            )
    for r in pts.of("up"):
        p = r["params"]
        for order, m in (r["result"].get("orders") or {"optimal": r["result"]["learned"]}).items():
            rows.append(
                {
                    "scheme": p["scheme"],
                    "elements": p["elements"],
                    "order": order,
                    "policy": "learned (up)",
                    "sum_rate": m["sum_rate"],
                    "total_path_length": m["total_path_length"],
                    "arrived": m["arrived"],
                    "qos_violations": m["qos_violations"],
                }
            )
    for r in pts.of("train", seed=0):
        p, m = r["params"], r["result"]["learned"]
        rows.append(
            {
                "scheme": p["scheme"],
                "elements": p["elements"],
                "order": "optimal",
                "policy": f"learned {p['algo']}",
                "sum_rate": m["sum_rate"],
                "total_path_length": m["total_path_length"],
                "arrived": m["arrived"],
                "qos_violations": m["qos_violations"],
            }
        )
    return rows


def _series(rows: list[dict], key: str = "sum_rate", **match: Any) -> tuple[list[int], list[float]]:
    sub = sorted((r for r in rows if all(r[k] == v for k, v in match.items())), key=lambda r: r["elements"])
    return [r["elements"] for r in sub], [r[key] for r in sub]


def _flat(rows: list[dict], scheme: str, policy: str, ks: list[int], key: str = "sum_rate") -> tuple[list, list]:
    """A scheme without RIS does not depend on K: its one learned point drawn across every K."""
    xs, ys = _series(rows, key, scheme=scheme, policy=policy, order="optimal")
    if scheme.startswith("Without") and len(xs) == 1 and ks:
        return [min(ks), max(ks)], ys * 2
    return xs, ys


def _fig_k(rows: list[dict], out: Path) -> list[str]:
    from risnoma.experiments.store import SCHEMES

    if not rows:
        return []
    _write_csv(out / "sum_rate_vs_k.csv", rows)
    ks = sorted({r["elements"] for r in rows if r["policy"] == "rate-aware"}) or sorted({r["elements"] for r in rows})
    figures = []
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5))
    for i, scheme in enumerate(SCHEMES):
        xs, ys = _series(rows, scheme=scheme, policy="rate-aware", order="optimal")
        if xs:
            ax.plot(xs, ys, "-o", color=f"C{i}", ms=4, label=f"{scheme} (rate-aware)")
        xs, ys = _flat(rows, scheme, "learned (up)", ks)
        if xs:
            ax.plot(xs, ys, "--s", color=f"C{i}", ms=7, mfc="white", label=f"{scheme} (learned, up)")
    ax.set(
        xlabel="number of RIS elements K",
        ylabel="trajectory sum-rate (bit/s/Hz)",
        title="the eight schemes: rate-aware planner (solid), learned D3QN (dashed)",
    )
    ax.legend(fontsize=7, ncol=2)
    for policy, style in (
        ("bound", "k:"),
        ("learned (up)", "-s"),
        ("learned d3qn", "-^"),
        ("learned double", "-v"),
        ("learned dueling", "-<"),
        ("learned dqn", "->"),
        ("rate-aware", "-o"),
        ("shortest", "-D"),
        ("greedy", "-x"),
        ("random", "-+"),
    ):
        xs, ys = _series(rows, scheme="RIS-NOMA", policy=policy, order="optimal")
        if xs:
            bx.plot(xs, ys, style, ms=5, label=policy)
    bx.set(
        xlabel="number of RIS elements K",
        ylabel="trajectory sum-rate (bit/s/Hz)",
        yscale="log",
        title="RIS-NOMA: every policy and the upper bound",
    )
    bx.legend(fontsize=7, ncol=2)
    for a in (ax, bx):
        a.grid(alpha=0.3)
    _save(fig, out / "sum_rate_vs_k.png")
    figures.append("sum_rate_vs_k.png")

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for i, scheme in enumerate(("RIS-NOMA", "RIS-OMA", "Without-RIS-NOMA", "Without-RIS-OMA")):
        xs, ys = _flat(rows, scheme, "learned (up)", ks, "total_path_length")
        if xs:
            ax.plot(xs, ys, "-s", color=f"C{i}", label=f"{scheme} (learned, up)")
        xs, ys = _series(rows, "total_path_length", scheme=scheme, policy="rate-aware", order="optimal")
        if xs:
            ax.plot(xs, ys, ":o", color=f"C{i}", ms=4, label=f"{scheme} (rate-aware)")
    ax.set(
        xlabel="number of RIS elements K", ylabel="total path length of the 3 robots (m)", title="path length against K"
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    _save(fig, out / "path_length_vs_k.png")
    figures.append("path_length_vs_k.png")

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for i, order in enumerate(ORDERS):
        for policy, style in (("learned (up)", "-s"), ("rate-aware", "--o"), ("shortest", ":D")):
            xs, ys = _series(rows, scheme="RIS-NOMA", policy=policy, order=order)
            if xs:
                ax.plot(xs, ys, style, color=f"C{i}", ms=5, label=f"{order} order, {policy}")
    ax.set(
        xlabel="number of RIS elements K",
        ylabel="trajectory sum-rate (bit/s/Hz)",
        title="RIS-NOMA decoding orders: optimal, random, fixed",
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    _save(fig, out / "orders.png")
    figures.append("orders.png")

    algo_rows = [r for r in rows if r["policy"].startswith("learned ") and r["policy"] != "learned (up)"]
    if algo_rows:
        fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.5))
        for algo, label in LABELS.items():
            for a, key in ((ax, "total_path_length"), (bx, "sum_rate")):
                xs, ys = _series(algo_rows, key, policy=f"learned {algo}")
                if xs:
                    a.plot(xs, ys, "-o", label=label)
        for a, key in ((ax, "total_path_length"), (bx, "sum_rate")):
            xs, ys = _flat(rows, "Without-RIS-NOMA", "learned (up)", ks, key)
            if xs:
                a.plot(xs, ys, "k--", label="Without-RIS-NOMA (learned, up)")
            a.grid(alpha=0.3)
            a.legend(fontsize=8)
            a.set_xlabel("number of RIS elements K")
        ax.set(ylabel="total path length (m)", title="the algorithms against K: path length")
        bx.set(ylabel="trajectory sum-rate (bit/s/Hz)", title="the algorithms against K: sum-rate")
        _save(fig, out / "algorithms_vs_k.png")
        figures.append("algorithms_vs_k.png")
    return figures


def _episode(folder: Path, index: int) -> SimpleNamespace | None:
    """Episode `index` of a learned point's evaluation, as the figures of learner.plots read it."""
    traj, report = folder / "trajectories.json", folder / "report.json"
    if not traj.exists() or not report.exists():
        return None
    steps = json.loads(traj.read_text())
    summary = json.loads(report.read_text())["policies"]["learned"]["episodes"][index]
    return SimpleNamespace(**steps["policies"]["learned"][index], **summary, endpoints=steps["endpoints"][index])


def _cumulative_length(positions: list, robot: int) -> np.ndarray:
    xy = np.asarray([step[robot] for step in positions])
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])


def _fig_trajectories(pts: Points, out: Path) -> tuple[dict[str, Any], list[str]]:
    """The learned RIS-NOMA and RIS-OMA trajectories at K = 30 on the set where NOMA does best
    (Algorithm 2's choice among the evaluation sets), and the rate along them."""
    from risnoma.learner.plots import trajectory_figure
    from risnoma.policy.room_config import RoomConfig

    noma = pts.one("up", scheme="RIS-NOMA", elements=K_SHOW)
    if noma is None:
        return {}, []
    per_set = noma["result"]["learned"]["per_set_sum_rate"]
    best = int(np.argmax(per_set))
    shown: dict[str, Any] = {"set": best}
    figures = []
    episodes = {}
    for scheme in ("RIS-NOMA", "RIS-OMA"):
        rec = pts.one("up", scheme=scheme, elements=K_SHOW)
        ep = _episode(pts.out / "runs" / rec["id"] / "eval", best) if rec else None
        if ep is None:
            continue
        episodes[scheme] = ep
        name = f"trajectory_{scheme}_K{K_SHOW}.png"
        trajectory_figure(
            RoomConfig(scheme=scheme, elements=K_SHOW),
            ep,
            out / name,
            f"{scheme}, K = {K_SHOW}, learned (up), evaluation set {best}: sum-rate "
            f"{ep.sum_rate:.1f} bit/s/Hz, {ep.steps} steps, paths "
            f"{', '.join(f'{v:.1f}' for v in ep.path_length)} m",
        )
        figures.append(name)
        shown[scheme] = {
            "sum_rate": ep.sum_rate,
            "steps": ep.steps,
            "path_length": ep.path_length,
            "stillness": [
                sum(1 for a, b in pairwise(ep.positions) if a[i] == b[i]) for i in range(len(ep.path_length))
            ],
        }
    if not episodes:
        return shown, figures
    fig, axes = plt.subplots(1, len(episodes), figsize=(6.5 * len(episodes), 4.2), squeeze=False, sharey=True)
    rows = []
    for ax, (scheme, ep) in zip(axes[0], episodes.items(), strict=True):
        for i in range(len(ep.path_length)):
            length = _cumulative_length(ep.positions, i)[1:]
            rate = [r[i] for r in ep.rates]
            ax.plot(length, rate, "-o", ms=2.5, label=f"robot {i}")
            k = int(np.argmax(rate))
            ax.plot(length[k], rate[k], "k*", ms=10)
            rows += [
                {"scheme": scheme, "robot": i, "step": s + 1, "path_m": round(float(length[s]), 3), "rate": rate[s]}
                for s in range(len(rate))
            ]
            shown[scheme].setdefault("max_rate_at_m", []).append(round(float(length[k]), 2))
        ax.set(xlabel="path length travelled (m)", title=f"{scheme}, K = {K_SHOW} (star: each robot's best rate)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("robot rate (bit/s/Hz)")
    _save(fig, out / f"rate_vs_path_K{K_SHOW}.png")
    _write_csv(out / f"rate_vs_path_K{K_SHOW}.csv", rows)
    figures.append(f"rate_vs_path_K{K_SHOW}.png")
    return shown, figures


def _table(header: list[str], rows: list[list[Any]]) -> str:
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return "-" if not math.isfinite(v) else f"{v:.1f}" if abs(v) >= 10 else f"{v:.3g}"
        return "-" if v is None else str(v)

    lines = [
        "| " + " | ".join(header) + " |",
        "| " + " | ".join("---" if i == 0 else "---:" for i in range(len(header))) + " |",
    ]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def _pm(mean: float, half: float, fmt: str) -> str:
    """mean ± half, '-' for a missing mean, the mean alone for a missing interval (one seed)."""
    if not math.isfinite(mean):
        return "-"
    return fmt.format(mean) + (f" ± {fmt.format(half)}" if math.isfinite(half) else "")


def _pair(a: float, b: float) -> str:
    return "-" if not (math.isfinite(a) and math.isfinite(b)) else f"{a:.1f} / {b:.1f}"


def _span(records: Any) -> str:
    """First start to last end of the points (their `finished` stamps less their wall time)."""
    import datetime as dt

    times = [(dt.datetime.fromisoformat(r["finished"]), r.get("wall_s", 0.0)) for r in records if r.get("finished")]
    if not times:
        return "-"
    start = min(t - dt.timedelta(seconds=w) for t, w in times)
    end = max(t for t, _ in times)
    minutes = (end - start).total_seconds() / 60
    return f"{int(minutes // 60)} h {int(minutes % 60):02d} min ({start:%Y-%m-%d %H:%M} to {end:%H:%M})"


def _verdict(ok: bool | None) -> str:
    return "agrees" if ok else "n/a" if ok is None else "**differs**"


def _params_section() -> str:
    from risnoma.policy.config import LearnerConfig
    from risnoma.policy.room_config import RoomConfig
    from risnoma.replay.config import ReplayConfig

    room, lc, rc = RoomConfig(), LearnerConfig(), ReplayConfig()
    rows = [
        ["C, path loss at 1 m", "-30 dB", "-30 dB (room.md)", "same"],
        ["noise power", "-75 dBW", "-75 dBW (room.md)", "same"],
        ["path-loss exponents AP-robot / RIS-robot / AP-RIS", "3.5 / 2.8 / 2.2", "3.5 / 2.8 / 2.2", "same"],
        ["AP power, AP height, RIS height, room", "10 dBm, 2 m, 3 m, 8 x 6 m", "10 dBm, 2 m, 3 m, 8 x 6 m", "same"],
        ["K, K~ (elements per sub-surface)", "20, 5", f"{room.elements}, {room.sub_elements}", "same"],
        [
            "replay memory",
            "1000",
            f"{rc.capacity:,} (prioritized, alpha {rc.alpha}, beta {rc.beta_start} -> {rc.beta_end})",
            "larger, prioritized (Ape-X)",
        ],
        ["episodes", "10000", "about 1000 per single-process run (100k room steps); `up`: 3 minutes", "fewer"],
        ["minibatch", "64", f"{rc.batch_size} (`up` and `train`: [replay] batch_size)", "larger"],
        ["discount", "0.9", f"{lc.gamma}", "same" if abs(lc.gamma - 0.9) < 1e-9 else "differs"],
        ["learning rate", "0.05", f"{lc.lr} (Adam)", "smaller (the paper does not name its optimiser)"],
        [
            "epsilon",
            "0.1",
            "1 -> 0.05 over 40% of the frames (`train`); Ape-X 0.4^(1 + 7 min(i, 7)/7) for actor i "
            "(`up`: 0.4 and 0.16 for two actors)",
            "annealed / per actor",
        ],
        ["network", "not stated", f"MLP {list(lc.hidden)}, dueling heads per action branch ({lc.algo})", "ours"],
        [
            "reward",
            "sum-rate with QoS",
            f"'{room.reward}' (room.md section 6): sum-rate, QoS shortfall penalised",
            "see room.md",
        ],
        [
            "termination",
            "all arrive",
            "all arrive, or the horizon (shortest path x (1 + slack)) runs out",
            "horizon added",
        ],
    ]
    return _table(["parameter", "paper", "ours", "departure"], rows)


def write_report(out: Path, profile: Any, points: list[Point], console: Console | None = None) -> Path:
    """Draw every figure whose points exist and write `out/REPORT.md`; returns its path."""
    from risnoma.experiments.store import K_DEFAULT

    pts = Points(out, points)
    pred_rows, pred_fig = _fig_prediction(pts, out)
    conv, conv_fig = _fig_convergence(pts, out)
    rows = _k_rows(pts)
    k_figs = _fig_k(rows, out)
    shown, traj_figs = _fig_trajectories(pts, out)
    ks = sorted({r["elements"] for r in rows if r["policy"] == "rate-aware"}) or sorted({r["elements"] for r in rows})

    def value(scheme: str, k: int, policy: str, key: str = "sum_rate", order: str = "optimal") -> float:
        for r in rows:
            if (r["scheme"], r["order"], r["policy"]) == (scheme, order, policy) and (
                r["elements"] == k or scheme.startswith("Without") and policy == "learned (up)"
            ):
                return r[key] if r[key] is not None else float("nan")
        return float("nan")

    md = [
        f"# risnoma reproduce: {profile.name}",
        "",
        f"Written {time.strftime('%Y-%m-%d %H:%M')} by `risnoma reproduce --{profile.name}` from "
        f"{len(pts.records)} of {len(points)} points (each in `points/`, with its spec and wall time).",
        f"Every learned and planner number is the mean over the same {profile.eval_sets} evaluation endpoint "
        "sets: the first candidates of the LSTM-ARIMA predictor (`candidates.json`), as in the paper's pipeline. "
        "Sum-rates are trajectory sum-rates (sum over steps and robots, bit/s/Hz); `learned (up)` is D3QN "
        "trained by the distributed system, `learned <algo>` the single-process trainer.",
        "",
    ]
    if pts.missing:
        md += [
            f"Missing points ({len(pts.missing)}): "
            + ", ".join(f"`{m}`" for m in pts.missing[:20])
            + (" ..." if len(pts.missing) > 20 else "")
            + "; the figures leave them out.",
            "",
        ]
    wall = sum(r.get("wall_s", 0) for r in pts.records.values())
    span = _span(pts.records.values())
    md += [
        f"Wall time on this machine (2 cores): {span} from the first point's start to the last one's end; "
        f"{wall / 60:.0f} minutes of point time in all (two one-core points ran at once, each `risnoma up` "
        "point alone).",
        "",
    ]
    verdicts: list[tuple[str, str, str, bool | None]] = []

    # Prediction
    md += ['## Prediction (paper Fig. "Prediction performance")', ""]
    if pred_fig:
        md += [
            f"![prediction]({pred_fig})",
            "",
            _table(
                ["generator", "N", "seeds", "LSTM", "ARIMA", "LSTM-ARIMA", "last value"],
                [
                    [
                        r["generator"],
                        r["n"],
                        r["seeds"],
                        f"{r['lstm_rmse']:.4f}",
                        f"{r['arima_rmse']:.4f}",
                        f"{r['fusion_critic_rmse']:.4f}",
                        f"{r['last_value_rmse']:.4f}",
                    ]
                    for r in pred_rows
                ],
            ),
            "",
        ]
        drift = sorted((r for r in pred_rows if r["generator"] == "drift"), key=lambda r: r["n"])
        if drift:
            best = {m: min(drift, key=lambda r: r[f"{m}_rmse"])["n"] for m in ("lstm", "arima", "fusion_critic")}
            fusion_wins = sum(r["fusion_critic_rmse"] <= min(r["lstm_rmse"], r["arima_rmse"]) for r in drift)
            md += [
                f"Best N (drift histories): LSTM {best['lstm']}, ARIMA {best['arima']}, fusion "
                f"{best['fusion_critic']} (paper: LSTM 80, ARIMA improves with N, fusion 90). The fusion beats "
                f"both models at {fusion_wins} of {len(drift)} N.",
                "",
            ]
            verdicts += [
                (
                    "The fusion is more accurate than LSTM and ARIMA alone",
                    "LSTM-ARIMA best",
                    f"fusion best at {fusion_wins}/{len(drift)} N",
                    fusion_wins >= len(drift) / 2,
                ),
                ("Fusion best at N = 90", "N = 90", f"N = {best['fusion_critic']}", best["fusion_critic"] == 90),
            ]
    else:
        md += ["(no prediction points)", ""]

    # Convergence
    md += ['## Convergence of D3QN, double, dueling and DQN (paper Fig. "Performance for D3QN")', ""]
    if conv_fig:
        md += [
            f"![convergence]({conv_fig})",
            "",
            f"Episodes to convergence: the first episode at which the trailing-{SMOOTH} mean return reaches "
            "90% of the way from its first window to its final level (mean of the last 10% of episodes); mean and "
            f"95% t-interval over seeds. Each run: {profile.frames:,} room steps, K = {K_DEFAULT}.",
            "",
            _table(
                [
                    "algorithm",
                    "seeds",
                    "episodes to convergence",
                    "paper",
                    "episodes run",
                    "final return",
                    "greedy sum-rate (eval)",
                    "train s",
                ],
                [
                    [
                        LABELS[a],
                        len(c["seeds"]),
                        _pm(c["convergence_mean"], c["convergence_ci95"], "{:.0f}")
                        + f" ({sum(v is not None for v in c['convergence_episodes'])}/{len(c['seeds'])} converged)",
                        c["paper"],
                        c["episodes"],
                        c["final_return"],
                        _pm(c["eval_mean"], c["eval_ci95"], "{:.1f}"),
                        f"{np.mean(c['train_s']):.0f}",
                    ]
                    for a, c in conv.items()
                ],
            ),
            "",
        ]
        if "d3qn" in conv and len(conv) > 1:
            others = [
                c["convergence_mean"] for a, c in conv.items() if a != "d3qn" and math.isfinite(c["convergence_mean"])
            ]
            d = conv["d3qn"]["convergence_mean"]
            ok = bool(others) and math.isfinite(d) and d <= min(others)
            verdicts.append(
                (
                    "D3QN converges in fewer episodes than double and dueling DQN",
                    "618 < 689, 723",
                    f"{d:.0f} vs " + ", ".join(f"{o:.0f}" for o in others),
                    ok,
                )
            )
            evals = {a: c["eval_mean"] for a, c in conv.items()}
            verdicts.append(
                (
                    "D3QN reaches the highest sum-rate of the algorithms",
                    "D3QN best",
                    ", ".join(f"{LABELS[a]} {v:.1f}" for a, v in evals.items()),
                    evals["d3qn"] >= max(evals.values()),
                )
            )
    else:
        md += ["(no training points)", ""]

    # Sum-rate vs K
    from risnoma.experiments.store import SCHEMES

    md += ['## Sum-rate against K for the eight schemes (paper Fig. "Elements")', ""]
    if "sum_rate_vs_k.png" in k_figs:
        md += [
            "![sum-rate vs K](sum_rate_vs_k.png)",
            "",
            "Rate-aware planner for every scheme, and the D3QN agent trained by `risnoma up` where one was trained:",
            "",
            _table(
                ["scheme", *[f"K = {k}" for k in ks], "learned (up)"],
                [
                    [
                        s,
                        *[value(s, k, "rate-aware") for k in ks],
                        " / ".join(
                            f"{value(s, k, 'learned (up)'):.1f} (K={k})"
                            for k in ks
                            if math.isfinite(value(s, k, "learned (up)"))
                        )
                        if not s.startswith("Without")
                        else value(s, ks[0], "learned (up)"),
                    ]
                    for s in SCHEMES
                ],
            ),
            "",
        ]
        md += [
            "Every policy on RIS-NOMA, with the upper bound (`actors/room/bound.py`):",
            "",
            _table(
                ["policy", *[f"K = {k}" for k in ks]],
                [
                    [p, *[value("RIS-NOMA", k, p) for k in ks]]
                    for p in ("learned (up)", *[f"learned {a}" for a in LABELS], *PLANNERS, "bound")
                ],
            ),
            "",
        ]
        gains = {}
        for policy in ("learned (up)", "rate-aware"):
            g = [
                10 * math.log10(value("RIS-NOMA", k, policy) / value("Without-RIS-OMA", k, policy))
                for k in ks
                if value("RIS-NOMA", k, policy) > 0 and value("Without-RIS-OMA", k, policy) > 0
            ]
            if g:
                gains[policy] = max(g)
        md += [
            "Largest gain of RIS-NOMA over Without-RIS-OMA: "
            + ", ".join(f"{p} {g:.2f} dB" for p, g in gains.items())
            + " (paper: 6.44 dB).",
            "",
        ]
        if gains:
            p = "learned (up)" if "learned (up)" in gains else "rate-aware"
            verdicts.append(
                (
                    "Largest gain of RIS-NOMA over Without-RIS-OMA",
                    "6.44 dB",
                    f"{gains[p]:.2f} dB ({p})",
                    abs(gains[p] - 6.44) <= 1.5,
                )
            )
        for policy in ("rate-aware", "learned (up)"):
            nm = [(value("RIS-NOMA", k, policy), value("RIS-OMA", k, policy)) for k in ks]
            nm = [(a, b) for a, b in nm if math.isfinite(a) and math.isfinite(b)]
            if nm:
                verdicts.append(
                    (
                        f"RIS-NOMA beats RIS-OMA at every K ({policy})",
                        "yes",
                        f"{sum(a > b for a, b in nm)}/{len(nm)} K",
                        all(a > b for a, b in nm),
                    )
                )
        ra = [value("RIS-NOMA", k, "rate-aware") for k in ks]
        verdicts.append(
            (
                "RIS-NOMA sum-rate grows with K (rate-aware)",
                "grows",
                " -> ".join(f"{v:.0f}" for v in ra),
                all(b >= a for a, b in pairwise(ra)),
            )
        )
        order_ok = [
            value("RIS-NOMA", k, "rate-aware") >= value(s, k, "rate-aware")
            for k in ks
            for s in (
                "RIS-NOMA-2bit",
                "RIS-NOMA-1bit",
                "RIS-Random-NOMA",
                "RIS-Fix-NOMA",
                "RIS-OMA",
                "Without-RIS-NOMA",
                "Without-RIS-OMA",
            )
        ]
        verdicts.append(
            (
                "RIS-NOMA beats the seven other schemes (rate-aware)",
                "yes",
                f"{sum(order_ok)}/{len(order_ok)} comparisons",
                all(order_ok),
            )
        )
        up_k = [k for k in ks if math.isfinite(value("RIS-NOMA", k, "learned (up)"))]
        if up_k:
            beats = [value("RIS-NOMA", k, "learned (up)") >= value("RIS-NOMA", k, "rate-aware") for k in up_k]
            verdicts.append(
                (
                    "(ours) the learned agent beats the rate-aware planner",
                    "-",
                    f"{sum(beats)}/{len(beats)} K",
                    None if not beats else all(beats),
                )
            )
    # Path length
    md += ['## Path length against K (paper Fig. "Pathlength")', ""]
    if "path_length_vs_k.png" in k_figs:
        md += [
            "![path length](path_length_vs_k.png)",
            "",
            _table(
                ["scheme", "policy", *[f"K = {k}" for k in ks]],
                [
                    [s, p, *[value(s, k, p, "total_path_length") for k in ks]]
                    for s in ("RIS-NOMA", "RIS-OMA", "Without-RIS-NOMA", "Without-RIS-OMA")
                    for p in ("learned (up)", "rate-aware")
                ],
            ),
            "",
            "Paper: RIS-NOMA 24.6 -> 28.2 m, RIS-OMA 28.5 -> 29.4 m as K grows; without RIS the longest.",
            "",
        ]
        up_k = [k for k in ks if math.isfinite(value("RIS-NOMA", k, "learned (up)", "total_path_length"))]
        if len(up_k) >= 2:
            a, b = (value("RIS-NOMA", k, "learned (up)", "total_path_length") for k in (up_k[0], up_k[-1]))
            verdicts.append(
                ("RIS-NOMA path length grows with K (learned)", "24.6 -> 28.2 m", f"{a:.1f} -> {b:.1f} m", b > a)
            )
    # Orders
    md += ['## Decoding orders (paper Fig. "Trajectory_order")', ""]
    if "orders.png" in k_figs:
        md += [
            "![orders](orders.png)",
            "",
            _table(
                ["order", "policy", *[f"K = {k}" for k in ks]],
                [
                    [o, p, *[value("RIS-NOMA", k, p, order=o) for k in ks]]
                    for o in ORDERS
                    for p in ("learned (up)", "rate-aware", "shortest")
                ],
            ),
            "",
            "The learned agent is the one trained under the optimal order, evaluated under each order.",
            "",
        ]
        opt = [
            value("RIS-NOMA", k, "rate-aware") >= max(value("RIS-NOMA", k, "rate-aware", order=o) for o in ORDERS[1:])
            for k in ks
        ]
        verdicts.append(
            ("The optimal order beats random and fixed (rate-aware)", "yes", f"{sum(opt)}/{len(opt)} K", all(opt))
        )
    # Trajectories
    md += [
        f'## Trajectories at K = {K_SHOW} (paper Figs. "path", "RadioNOMA", "RadioOMA", "sum-rate vs path length")',
        "",
    ]
    if traj_figs:
        md += [f"![{f}]({f})" for f in traj_figs] + [""]
        for scheme in ("RIS-NOMA", "RIS-OMA"):
            if scheme in shown:
                s = shown[scheme]
                md.append(
                    f"- {scheme}, evaluation set {shown['set']}: sum-rate {s['sum_rate']:.1f}, paths "
                    f"{', '.join(f'{v:.1f}' for v in s['path_length'])} m (total {sum(s['path_length']):.1f} m), "
                    f"stillness steps {s['stillness']}, best rate of each robot after "
                    f"{', '.join(str(v) for v in s.get('max_rate_at_m', []))} m."
                )
        md += [
            "",
            "Paper (K = 30, RIS-NOMA): paths 7.8, 9.1, 9.5 m; best rates after 2.6, 2.8, 3.2 m; robot 1 still "
            "17 times, robot 2 4 times.",
            "",
        ]
    else:
        md += [f"(no learned RIS-NOMA point at K = {K_SHOW})", ""]
    if "algorithms_vs_k.png" in k_figs:
        md += [
            '## The algorithms against K (paper Figs. "length_al" and "sum-rate vs path length by algorithms")',
            "",
            "![algorithms vs K](algorithms_vs_k.png)",
            "",
            _table(
                [
                    "algorithm",
                    *[
                        f"K = {k}: path m / sum-rate"
                        for k in sorted({r["elements"] for r in rows if r["policy"] == "learned d3qn"})
                    ],
                ],
                [
                    [
                        LABELS[a],
                        *[
                            _pair(
                                value("RIS-NOMA", k, f"learned {a}", "total_path_length"),
                                value("RIS-NOMA", k, f"learned {a}"),
                            )
                            for k in sorted({r["elements"] for r in rows if r["policy"] == "learned d3qn"})
                        ],
                    ]
                    for a in LABELS
                ],
            ),
            "",
            "Single-process training, seed 0 at each K.",
            "",
        ]
    # Algorithm 2
    chosen = (pts.one("up", scheme="RIS-NOMA", elements=K_DEFAULT) or {}).get("result", {}).get("optimal_pair")
    if chosen:
        md += [
            "## Algorithm 2's optimal pair",
            "",
            f"`risnoma up` at K = {K_DEFAULT} ranked the predictor's candidates after training: candidate "
            f"{chosen['candidate_index']}, sum-rate {chosen['sum_rate']:.1f} bit/s/Hz (upper bound "
            f"{chosen.get('upper_bound', float('nan')):.1f}), arrived {chosen['arrived']}, "
            f"{chosen['qos_violations']} QoS violations; endpoints (x0, y0, x1, y1 per robot, m): "
            f"{chosen['endpoints']}.",
            "",
        ]
    # Verdicts
    md += [
        "## Where we agree with the paper and where not",
        "",
        _table(["claim", "paper", "ours", "verdict"], [[c, p, o, _verdict(v)] for c, p, o, v in verdicts]),
        "",
    ]
    discussion = out / "DISCUSSION.md"  # written by hand after a run; kept across re-draws
    if discussion.exists():
        md += ["## Discussion", "", discussion.read_text().strip(), ""]
    md += ["## Simulation parameters: the paper's beside ours", "", _params_section(), ""]
    path = out / "REPORT.md"
    path.write_text("\n".join(md) + "\n")
    (out / "report.json").write_text(
        json.dumps(
            {
                "convergence": conv,
                "trajectories": shown,
                "verdicts": [dict(zip(("claim", "paper", "ours", "agrees"), v, strict=True)) for v in verdicts],
            },
            indent=1,
        )
    )
    return path
