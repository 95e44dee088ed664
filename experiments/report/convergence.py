"""The convergence figure (paper Fig. "Performance for D3QN"): the four algorithms' training curves,
episodes to convergence and the final greedy sum-rate, with its table and verdicts."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from risnoma.experiments.report.common import (  # noqa: E402
    LABELS,
    Points,
    Report,
    _mean_ci,
    _pm,
    _save,
    _t95,
    _table,
    _write_csv,
    ranked_first,
)

PAPER_CONVERGENCE = {"d3qn": 618, "double": 689, "dueling": 723}
SMOOTH = 50  # episodes in the smoothing window of the convergence curves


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


def convergence_section(rep: Report, conv: dict[str, Any], conv_fig: str | None) -> None:
    """The convergence section of REPORT.md."""
    md, verdicts = rep.md, rep.verdicts
    from risnoma.experiments.store import K_DEFAULT

    profile = rep.profile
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
            # judged on the seeds' 95% intervals: an order inside them is stated as unresolved
            others = [
                (c["convergence_mean"], c["convergence_ci95"])
                for a, c in conv.items()
                if a != "d3qn" and math.isfinite(c["convergence_mean"])
            ]
            d = (conv["d3qn"]["convergence_mean"], conv["d3qn"]["convergence_ci95"])
            verdicts.append(
                (
                    "D3QN converges in fewer episodes than double and dueling DQN",
                    "618 < 689, 723",
                    _pm(*d, "{:.0f}") + " vs " + ", ".join(_pm(*o, "{:.0f}") for o in others),
                    ranked_first(d, others, lower_is_better=True) if math.isfinite(d[0]) and others else False,
                )
            )
            evals = {a: (c["eval_mean"], c["eval_ci95"]) for a, c in conv.items()}
            verdicts.append(
                (
                    "D3QN reaches the highest sum-rate of the algorithms",
                    "D3QN best",
                    ", ".join(f"{LABELS[a]} " + _pm(*v, "{:.1f}") for a, v in evals.items()),
                    ranked_first(evals["d3qn"], [v for a, v in evals.items() if a != "d3qn"], lower_is_better=False),
                )
            )
    else:
        md += ["(no training points)", ""]
