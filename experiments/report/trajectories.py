"""The trajectory figures at K = 30 (paper Figs. "path", "RadioNOMA", "RadioOMA", "sum-rate vs
path length"): the learned agent's paths on one evaluation set, with their section."""

from __future__ import annotations

import json
from itertools import pairwise
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from risnoma.experiments.report.common import K_SHOW, Points, Report, _save, _write_csv  # noqa: E402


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


def trajectories_section(rep: Report, shown: dict[str, Any], traj_figs: list[str]) -> None:
    """The trajectories section of REPORT.md."""
    md = rep.md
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
    elif (done := rep.pts.one("up", scheme="RIS-NOMA", elements=K_SHOW)) is None:
        md += [f"(no learned RIS-NOMA point at K = {K_SHOW})", ""]
    else:  # the points keep the sum-rates; the trajectories are read from the runs' evaluations
        md += [
            f"(the learned RIS-NOMA point at K = {K_SHOW} is done, `points/{done['id']}.json`, but its run's "
            f"evaluation, `runs/{done['id']}/eval/` (trajectories.json, report.json), is not in {rep.out}: the "
            "trajectories are drawn from it. To draw them, remove the point's file and run `risnoma reproduce "
            "--only up` with this profile and --out again: it learns that point anew)",
            "",
        ]
