"""The figures and REPORT.md of `risnoma reproduce`, drawn from the points it ran (never re-run here).

Each figure is a PNG with the CSV of its points beside it; REPORT.md shows every figure, our
numbers beside the paper's, and a verdict for each claim of the paper that the points can check.
Figures whose points are missing (a smaller profile, a failed point) are left out and REPORT.md
says which; a learned point stored under earlier defaults (another settings digest) and not learned
again is shown, and REPORT.md lists it as such.

Parts: `common` (the records, the report being written, table and file writers), `prediction`,
`convergence`, `rates` (the figures against K), `trajectories` and `params`; each figure's table
and drawing stand together in its module, and `write_report` puts the sections in order.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from rich.console import Console

from risnoma.experiments.points import Point
from risnoma.experiments.report.common import Points, Report, _span, _table, _verdict
from risnoma.experiments.report.convergence import _fig_convergence, convergence_episode, convergence_section
from risnoma.experiments.report.params import _params_section
from risnoma.experiments.report.prediction import _fig_prediction, prediction_section
from risnoma.experiments.report.rates import (
    _fig_k,
    _k_rows,
    algorithms_section,
    orders_section,
    path_length_section,
    sum_rate_section,
)
from risnoma.experiments.report.trajectories import _fig_trajectories, trajectories_section

__all__ = ["write_report", "convergence_episode"]


def write_report(out: Path, profile: Any, points: list[Point], console: Console | None = None) -> Path:
    """Draw every figure whose points exist and write `out/REPORT.md`; returns its path."""
    from risnoma.experiments.store import K_DEFAULT

    pts = Points(out, points)
    pred_rows, pred_fig = _fig_prediction(pts, out)
    conv, conv_fig = _fig_convergence(pts, out)
    rows = _k_rows(pts)
    k_figs = _fig_k(rows, out)
    shown, traj_figs = _fig_trajectories(pts, out)
    rep = Report(out, profile, pts, rows, k_figs)
    md, verdicts = rep.md, rep.verdicts
    md += [
        f"# risnoma reproduce: {profile.name}",
        "",
        f"Written {time.strftime('%Y-%m-%d %H:%M')} by `risnoma reproduce --{profile.name}` from "
        f"{len(pts.records)} of {len(points)} points (each in `points/`, with its spec and wall time"
        + (f"; {len(pts.earlier)} of them learned under earlier defaults, listed below" if pts.earlier else "")
        + ").",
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
    if pts.earlier:
        md += [
            f"Learned under earlier defaults ({len(pts.earlier)}): "
            + ", ".join(f"`{m}`" for m in list(pts.earlier)[:20])
            + (" ..." if len(pts.earlier) > 20 else "")
            + "; their settings digest is not the current defaults' (deploy/local.toml), so "
            f"`risnoma reproduce --{profile.name}` learns them again; shown as they were learned.",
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
    prediction_section(rep, pred_rows, pred_fig)
    convergence_section(rep, conv, conv_fig)
    sum_rate_section(rep)
    path_length_section(rep)
    orders_section(rep)
    trajectories_section(rep, shown, traj_figs)
    algorithms_section(rep)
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
