"""What every part of the report shares: the records of one reproduction (`Points`), the
section being written (`Report`: its Markdown lines, the verdicts, each (scheme, K, policy)'s
value), and the small writers of CSV, PNG and Markdown tables."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from risnoma.experiments.points import Point  # noqa: E402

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
        # learned under other defaults and not learned again: shown, and listed as such
        self.earlier = {p.id: r for p in points if p.id not in self.records and (r := store.get(p, True)) is not None}
        self.records.update(self.earlier)
        self.missing = [p.id for p in points if p.id not in self.records]
        self.points = points

    def planned(self, kind: str, **match: Any) -> list[Point]:
        """The profile's points of `kind` whose params match, done or not."""
        return [p for p in self.points if p.kind == kind and all(p.params.get(k) == v for k, v in match.items())]

    def of(self, kind: str, **match: Any) -> list[dict[str, Any]]:
        """The records of the points done among `planned(kind, **match)`."""
        return [r for p in self.planned(kind, **match) if (r := self.records.get(p.id)) is not None]

    def one(self, kind: str, **match: Any) -> dict[str, Any] | None:
        found = self.of(kind, **match)
        return found[0] if found else None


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
    until = f"{end:%H:%M}" if end.date() == start.date() else f"{end:%Y-%m-%d %H:%M}"
    return f"{int(minutes // 60)} h {int(minutes % 60):02d} min ({start:%Y-%m-%d %H:%M} to {until})"


UNRESOLVED = "unresolved (95% intervals overlap)"


def _verdict(ok: bool | None | str) -> str:
    """agrees (True), differs (False), n/a (None), or the word given (`UNRESOLVED`)."""
    if isinstance(ok, str):
        return ok
    return "agrees" if ok else "n/a" if ok is None else "**differs**"


def ranked_first(best: tuple[float, float], others: list[tuple[float, float]], lower_is_better: bool) -> bool | str:
    """Whether the (mean, 95% half-width) `best` ranks first among `others`: True where its interval
    lies apart from every other's on the better side, False where some other's lies apart on the
    better side of it, else `UNRESOLVED` (a NaN half-width, one seed, never resolves)."""
    sign = 1.0 if lower_is_better else -1.0

    def ahead(
        a: tuple[float, float], b: tuple[float, float]
    ) -> bool:  # a's interval apart from b's, on the better side
        return sign * (a[0] - b[0]) + a[1] + b[1] < 0

    if others and all(ahead(best, o) for o in others):
        return True
    if any(ahead(o, best) for o in others):
        return False
    return UNRESOLVED


class Report:
    """The report being written: its Markdown lines, the verdicts (claim, paper, ours, agrees) and
    the rows of every (scheme, K, order, policy) the figures drew."""

    def __init__(self, out: Path, profile: Any, pts: Points, rows: list[dict[str, Any]], k_figs: list[str]) -> None:
        self.out, self.profile, self.pts, self.rows, self.k_figs = out, profile, pts, rows, k_figs
        self.md: list[str] = []
        self.verdicts: list[tuple[str, str, str, bool | None | str]] = []
        self.ks = sorted({r["elements"] for r in rows if r["policy"] == "rate-aware"}) or sorted(
            {r["elements"] for r in rows}
        )

    def planned(self, scheme: str, policy: str) -> bool:
        """Whether the profile plans a point, done or not, that measures `policy` on `scheme` at one of
        the report's K (learned without a RIS: at any K); the tables leave out the rows it does not
        (the smoke profile plans four schemes of eight and trains its algorithms at another K)."""
        if policy == "learned (up)":
            points = self.pts.planned("up", scheme=scheme)
            if scheme.startswith("Without"):
                return bool(points)
        elif policy.startswith("learned "):
            points = self.pts.planned("train", scheme=scheme, algo=policy.removeprefix("learned "))
        else:
            points = self.pts.planned("planners", scheme=scheme)
        return any(p.params.get("elements") in self.ks for p in points)

    def value(self, scheme: str, k: int, policy: str, key: str = "sum_rate", order: str = "optimal") -> float:
        for r in self.rows:
            if (r["scheme"], r["order"], r["policy"]) == (scheme, order, policy) and (
                r["elements"] == k or scheme.startswith("Without") and policy == "learned (up)"
            ):
                return r[key] if r[key] is not None else float("nan")
        return float("nan")
