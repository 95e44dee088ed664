"""The prediction figure (paper Fig. "Prediction performance"): RMSE of LSTM, ARIMA and their fusion
against N, its table and its verdicts."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from risnoma.experiments.report.common import Points, Report, _save, _table, _write_csv  # noqa: E402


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


def prediction_section(rep: Report, pred_rows: list[dict], pred_fig: str | None) -> None:
    """The prediction section of REPORT.md."""
    md, verdicts = rep.md, rep.verdicts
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
