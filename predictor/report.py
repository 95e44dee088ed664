"""`risnoma predictor report`: the table of predictor.md (paper Fig. "Prediction performance").

For each generator and N it fits the model with the acceptance loop on K seeded histories and
prints the test-part RMSE (normalised, eq. (9)) of the LSTM, ARIMA, both fusions and the naive
baselines, averaged over the seeds, each with its indicator I, and how many fits were accepted.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tyro
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from risnoma.predictor.history import Generator, generate
from risnoma.predictor.model import MODELS, ModelConfig, fit
from risnoma.predictor.threads import limit_threads

log = logging.getLogger("predictor.report")

LABELS = {
    "lstm": "LSTM",
    "arima": "ARIMA",
    "fusion_critic": "fusion CRITIC",
    "fusion_inverse_error": "fusion 1/MSE",
    "last_value": "last value",
    "train_mean": "train mean",
}
SHORT = {
    "lstm": "LSTM",
    "arima": "ARIMA",
    "fusion_critic": "F-CRITIC",
    "fusion_inverse_error": "F-1/MSE",
    "last_value": "last",
    "train_mean": "mean",
}


@dataclass
class ReportConfig:
    """Prediction performance of every model for several N, averaged over seeds."""

    n: tuple[int, ...] = (50, 60, 70, 80, 90, 100)
    """units N to evaluate (the history holds 6N missions)."""
    generator: Literal["drift", "uniform", "both"] = "both"
    """history generator(s)."""
    seeds: int = 3
    """K: seeded histories per (generator, N); seed k generates the history and starts the LSTM."""
    json: bool = False
    """print the rows as JSON instead of a table."""
    plot: Path | None = None
    """write a figure of RMSE against N (one panel per generator) to this file."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """the model's settings."""


def run_report(cfg: ReportConfig, console: Console | None = None) -> list[dict[str, Any]]:
    """Fit every (generator, N, seed) and return one row per (generator, N) with mean/std metrics."""
    generators: tuple[Generator, ...] = ("drift", "uniform") if cfg.generator == "both" else (cfg.generator,)
    jobs = [(g, n, s) for g in generators for n in cfg.n for s in range(cfg.seeds)]
    per: dict[tuple[Generator, int], list[dict[str, Any]]] = {}
    with Progress(console=console or Console(stderr=True), transient=True) as progress:
        task = progress.add_task("fitting", total=len(jobs))
        for g, n, s in jobs:
            progress.update(task, description=f"{g} N={n} seed={s}")
            model = fit(generate(g, n, seed=s), cfg.model, seed=s, generator=g)
            per.setdefault((g, n), []).append({**model.report(), "seed": s})
            progress.advance(task)
    rows = []
    for (g, n), fits in per.items():
        row: dict[str, Any] = {"generator": g, "n": n, "seeds": len(fits)}
        for name in MODELS:
            values = np.array([f["metrics"][name]["rmse"] for f in fits])
            row[name] = {
                "rmse": float(values.mean()),
                "rmse_std": float(values.std()),
                "indicator": float(np.mean([f["metrics"][name]["indicator"] for f in fits])),
                "rmse_m": float(np.mean([f["metrics"][name]["rmse_m"] for f in fits])),
            }
        row["accepted"] = sum(bool(f["accepted"]) for f in fits)
        row["train_s"] = float(np.mean([f["train_s"] for f in fits]))
        row["weights_critic"] = np.mean([f["metrics"]["weights"]["critic"] for f in fits], axis=0).tolist()
        row["arima_orders"] = [f["arima_orders"] for f in fits]
        rows.append(row)
    return rows


def render(rows: list[dict[str, Any]], console: Console) -> None:
    """Print the rows as a rich table: each model's cell holds its RMSE and, below it, its
    indicator I; the best RMSE of each row is bold (fits in 100 columns)."""
    table = Table(title="test-part RMSE (normalised, mean over seeds) and below it the indicator I", show_lines=True)
    for col in ("gen", "N", *(SHORT[m] for m in MODELS), "acc", "fit s"):
        table.add_column(col, justify="right")
    for row in rows:
        best = min(MODELS, key=lambda m: row[m]["rmse"])
        cells = []
        for m in MODELS:
            rmse = f"[bold]{row[m]['rmse']:.4f}[/bold]" if m == best else f"{row[m]['rmse']:.4f}"
            cells.append(f"{rmse}\n[dim]I[/dim] {row[m]['indicator']:.3f}")
        table.add_row(
            row["generator"], str(row["n"]), *cells, f"{row['accepted']}/{row['seeds']}", f"{row['train_s']:.1f}"
        )
    console.print(table)
    console.print(
        "I = sqrt(mean |prediction - truth|) on the test part, normalised; "
        "acc = fits whose fusion passed I <= threshold",
        style="dim",
    )


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    """RMSE against N, one panel per generator, like the paper's prediction-performance figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    generators = sorted({r["generator"] for r in rows})
    fig, axes = plt.subplots(1, len(generators), figsize=(6 * len(generators), 4), squeeze=False)
    for ax, g in zip(axes[0], generators, strict=True):
        sub = sorted((r for r in rows if r["generator"] == g), key=lambda r: r["n"])
        ns = [r["n"] for r in sub]
        for m in MODELS:
            style = "--" if m in ("last_value", "train_mean") else "-o"
            ax.errorbar(
                ns,
                [r[m]["rmse"] for r in sub],
                yerr=[r[m]["rmse_std"] for r in sub],
                fmt=style,
                capsize=3,
                label=LABELS[m],
            )
        ax.set(title=f"{g} histories", xlabel="N", ylabel="RMSE (normalised)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str]) -> int:
    """Entry point of `risnoma predictor report ...`."""
    cfg = tyro.cli(ReportConfig, args=argv, prog="risnoma predictor report")
    logging.basicConfig(
        level=logging.WARNING, format="%(asctime)s predictor/report %(levelname)s %(name)s: %(message)s"
    )
    logging.getLogger("predictor.model").setLevel(logging.ERROR)  # uniform never passes I: expected here
    if not cfg.n or min(cfg.n) < 10 or cfg.seeds < 1:
        print("risnoma predictor report: --n values must be >= 10 and --seeds >= 1", file=sys.stderr)
        return 2
    limit_threads(1)
    console = Console(width=max(Console().width, 110))
    rows = run_report(cfg, Console(stderr=True))
    if cfg.json:
        print(
            json.dumps(
                {"config": dataclasses.asdict(cfg) | {"plot": str(cfg.plot) if cfg.plot else None}, "rows": rows},
                indent=1,
            )
        )
    else:
        render(rows, console)
    if cfg.plot is not None:
        plot(rows, cfg.plot)
        log.warning("figure written to %s", cfg.plot)
    return 0
