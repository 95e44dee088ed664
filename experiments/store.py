"""What the reproduction's planner and its report share: the paper's algorithms, schemes and
default K, and the store of finished points (`<out>/points/<id>.json`). `reproduce` writes the
store and `report` reads it; neither imports the other for these.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from risnoma.experiments.points import Point

ALGOS = ("d3qn", "double", "dueling", "dqn")
SCHEMES = (
    "RIS-NOMA",
    "RIS-NOMA-2bit",
    "RIS-NOMA-1bit",
    "RIS-Random-NOMA",
    "RIS-Fix-NOMA",
    "RIS-OMA",
    "Without-RIS-NOMA",
    "Without-RIS-OMA",
)
K_DEFAULT = 20  # the paper's default number of RIS elements


class Store:
    """`<out>/points/<id>.json`: a point's record, written atomically, read back when its spec matches."""

    def __init__(self, out: Path) -> None:
        self.dir = out / "points"
        self.dir.mkdir(parents=True, exist_ok=True)

    def get(self, point: Point, earlier_settings: bool = False) -> dict[str, Any] | None:
        """The record of `point` when its spec matches; with `earlier_settings`, also one learned
        under other defaults (its params alike but for the `settings` digest): what the report shows,
        flagged, where the point was not learned again."""
        path = self.dir / f"{point.id}.json"
        if not path.exists():
            return None
        try:
            record = json.loads(path.read_text())
        except json.JSONDecodeError:
            return None  # a torn file: the point is run again
        if {"kind": record.get("kind"), "params": record.get("params")} == point.spec():
            return record
        params = record.get("params")
        alike = (
            earlier_settings
            and "settings" in point.params
            and record.get("kind") == point.kind
            and isinstance(params, dict)
            and {**params, "settings": None} == {**point.params, "settings": None}
        )
        return record if alike else None

    def put(self, record: dict[str, Any]) -> None:
        path = self.dir / f"{record['id']}.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(record, indent=1))
        tmp.replace(path)

    def all(self) -> dict[str, dict[str, Any]]:
        return {p.stem: json.loads(p.read_text()) for p in sorted(self.dir.glob("*.json"))}
