"""The trainer's progress bar (rich): frames, episodes, updates/s, recent episode sum-rate."""

from __future__ import annotations

import math
from types import TracebackType
from typing import Any

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


class TrainProgress:
    """A context manager around a rich `Progress`; a no-op when disabled.

    The bar counts frames (or episodes, when only an episode budget is given)."""

    def __init__(self, enabled: bool, frames: int | None, episodes: int | None) -> None:
        self.by_episodes = frames is None
        self.total = episodes if self.by_episodes else frames
        self._progress: Progress | None = None
        if enabled:
            self._progress = Progress(
                TextColumn("[bold]train"),
                BarColumn(bar_width=20),
                TextColumn("{task.fields[info]}"),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
            )
            self._task = self._progress.add_task("train", total=self.total, info="")

    def __enter__(self) -> TrainProgress:
        if self._progress is not None:
            self._progress.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._progress is not None:
            self._progress.stop()

    def update(self, row: dict[str, Any]) -> None:
        """Show the counters and rates of one metrics row."""
        if self._progress is None:
            return
        rate = row.get("recent_sum_rate", math.nan)
        info = (
            f"{row['frames']} frames  {row['episodes']} ep  {row['updates']} upd  "
            f"{row['updates_per_s']:.0f} upd/s  eps {row['eps']:.2f}  "
            f"sum-rate {'-' if math.isnan(rate) else f'{rate:.1f}'}"
        )
        done = row["episodes"] if self.by_episodes else row["frames"]
        self._progress.update(self._task, completed=min(done, self.total or done), info=info)
