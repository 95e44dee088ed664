"""The figures against K: sum-rate of the eight schemes (paper Fig. "Elements"), path length
("Pathlength"), decoding orders ("Trajectory_order") and the algorithms ("length_al"), each with
its table and verdicts."""

from __future__ import annotations

import math
from itertools import pairwise
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from risnoma.experiments.points import ORDERS, PLANNERS  # noqa: E402
from risnoma.experiments.report.common import LABELS, Points, Report, _pair, _save, _table, _write_csv  # noqa: E402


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


def sum_rate_section(rep: Report) -> None:
    """Sum-rate against K for the eight schemes."""
    md, verdicts, value, ks, k_figs = rep.md, rep.verdicts, rep.value, rep.ks, rep.k_figs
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
                        else value(s, ks[0], "learned (up)")
                        if rep.planned(s, "learned (up)")
                        else "",
                    ]
                    for s in SCHEMES
                    if rep.planned(s, "rate-aware") or rep.planned(s, "learned (up)")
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
                    if rep.planned("RIS-NOMA", p)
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
        # The RIS's gain as learned: learned RIS-NOMA at each K above the learned Without-RIS-NOMA
        # (one agent: without a RIS, K changes nothing).
        without = value("Without-RIS-NOMA", ks[0], "learned (up)")
        learned = [v for v in (value("RIS-NOMA", k, "learned (up)") for k in ks) if math.isfinite(v)]
        if learned and math.isfinite(without):
            verdicts.append(
                (
                    "RIS-NOMA beats Without-RIS-NOMA at every K (learned (up))",
                    "yes",
                    f"{sum(v > without for v in learned)}/{len(learned)} K",
                    all(v > without for v in learned),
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
        order_ok = [  # over the schemes planned (the smoke profile plans four)
            value("RIS-NOMA", k, "rate-aware") >= value(s, k, "rate-aware")
            for k in ks
            for s in SCHEMES
            if s != "RIS-NOMA" and math.isfinite(value(s, k, "rate-aware"))
        ]
        verdicts.append(
            (
                "RIS-NOMA beats the other schemes (rate-aware)",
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


def path_length_section(rep: Report) -> None:
    """Path length against K."""
    md, verdicts, value, ks, k_figs = rep.md, rep.verdicts, rep.value, rep.ks, rep.k_figs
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
                    if rep.planned(s, p)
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


def orders_section(rep: Report) -> None:
    """The decoding orders."""
    md, verdicts, value, ks, k_figs = rep.md, rep.verdicts, rep.value, rep.ks, rep.k_figs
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


def algorithms_section(rep: Report) -> None:
    """The four algorithms against K."""
    md, value, rows, k_figs = rep.md, rep.value, rep.rows, rep.k_figs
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
