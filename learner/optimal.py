"""Algorithm 2's last line: "obtain the optimal initial-final pair from the N explored pairs
according to the reward".

The trained greedy policy is rolled out once on every candidate endpoint set (`risnoma evaluate`:
all side by side in one batched env, with a fixed seed, so the same checkpoint and sets give the
same numbers), and the sets are ranked. The rule: a set whose trajectory does not bring every robot to its goal cannot
be the optimal pair, so sets that arrive come first; within each group, the higher trajectory
sum-rate first (ties: fewer QoS violations, then fewer refused moves, then the earlier set).

`optimal_endpoints.json` holds `sets` (every candidate, best first, in the [S][X][4] metres layout
`risnoma evaluate --endpoints` reads, so the file itself can be passed back) and, in the same
order, each one's sum-rate, arrival, QoS violations, refused moves, steps, mean path length and
its index among the candidates as given; `chosen` is the first.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

RULE = (
    "arrived sets first, then by trajectory sum-rate (higher first); ties: fewer QoS violations, "
    "fewer refused moves, earlier candidate"
)


def rank(reports: list[Any]) -> list[int]:
    """Candidate indices, best first, by `RULE`."""
    return sorted(
        range(len(reports)),
        key=lambda i: (not reports[i].arrived, -reports[i].sum_rate, reports[i].qos_violations, reports[i].refused, i),
    )


def ranking(sets: np.ndarray, reports: list[Any], policy: str, source: str) -> dict[str, Any]:
    """The document `optimal_endpoints.json` holds (see the module docstring)."""
    order = rank(reports)
    rows = [reports[i] for i in order]
    doc: dict[str, Any] = {
        "rule": RULE,
        "policy": policy,
        "source": source,
        "candidates": len(reports),
        "sets": [np.asarray(sets[i]).tolist() for i in order],
        "candidate_index": order,
        "sum_rate": [r.sum_rate for r in rows],
        "arrived": [r.arrived for r in rows],
        "qos_violations": [r.qos_violations for r in rows],
        "refused": [r.refused for r in rows],
        "steps": [r.steps for r in rows],
        "path_length_m": [float(np.mean(r.path_length)) if r.path_length else 0.0 for r in rows],
    }
    best = rows[0]
    doc["chosen"] = {
        "candidate_index": order[0],
        "endpoints": doc["sets"][0],
        "sum_rate": best.sum_rate,
        "arrived": best.arrived,
        "qos_violations": best.qos_violations,
        "refused": best.refused,
        "steps": best.steps,
    }
    doc["arrived_count"] = sum(r.arrived for r in reports)
    return doc


def write_optimal(
    room: Any,
    sets: np.ndarray,
    reports: list[Any],
    policy: str,
    out: Path,
    source: str = "",
    bound: list[float] | None = None,
) -> dict[str, Any]:
    """Rank `policy`'s rollouts `reports` of `sets` (one each) and write `optimal_endpoints.json`
    (with each candidate's upper bound, when given) and the chosen trajectory's figure
    `optimal_trajectory.png` under `out`. Returns the document."""
    from risnoma.learner.plots import trajectory_figure

    doc = ranking(np.asarray(sets, dtype=np.float64), reports, policy, source)
    if bound is not None:  # in the ranking's order
        doc["upper_bound"] = [float(bound[i]) for i in doc["candidate_index"]]
        doc["chosen"]["upper_bound"] = doc["upper_bound"][0]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    best = reports[doc["chosen"]["candidate_index"]]
    doc["figure"] = str(
        trajectory_figure(
            room,
            best,
            out / "optimal_trajectory.png",
            f"optimal pair (candidate {doc['chosen']['candidate_index']} of "
            f"{len(sets)}): sum-rate {best.sum_rate:.1f} bit/s/Hz, {best.steps} steps",
        )
    )
    (out / "optimal_endpoints.json").write_text(json.dumps(doc, indent=1))
    return doc


def describe(doc: dict[str, Any]) -> str:
    """One line for a summary."""
    c = doc["chosen"]
    return (
        f"optimal pair: candidate {c['candidate_index']} of {doc['candidates']} ({doc['source'] or 'given'}), "
        f"sum-rate {c['sum_rate']:.1f} bit/s/Hz, {'arrived' if c['arrived'] else 'NOT arrived'}, "
        f"{c['qos_violations']} QoS violations, {c['refused']} refused moves; "
        f"{doc['arrived_count']}/{doc['candidates']} candidates arrive"
    )


__all__ = ["RULE", "rank", "ranking", "write_optimal", "describe"]
