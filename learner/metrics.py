"""Episode statistics from collector batches, the run folder's CSV files, and its TensorBoard curves."""

from __future__ import annotations

import csv
import functools
import logging
import math
from collections import deque
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDictBase

if TYPE_CHECKING:
    from torchrl.record.loggers import Logger

log = logging.getLogger("risnoma.learner")


class EpisodeTracker:
    """Accumulates per-room return, sum-rate, refusals and QoS violations across collector batches
    ([B, T] tensordicts) and reports each episode when its room is done."""

    def __init__(self, n_envs: int, window: int = 50) -> None:
        self._sums = torch.zeros(n_envs, 4, dtype=torch.float64)  # return, sum_rate, refused, qos
        self._steps = torch.zeros(n_envs, dtype=torch.long)
        self.recent: deque[dict[str, float]] = deque(maxlen=window)

    def update(self, batch: TensorDictBase) -> list[dict[str, float]]:
        """Fold in one batch [B, T]; returns the episodes that ended in it."""
        nxt = batch["next"]
        cols = [
            nxt["reward"],
            nxt.get("sum_rate", torch.zeros_like(nxt["reward"])),
            nxt.get("refused", torch.zeros_like(nxt["reward"])),
            nxt.get("qos_violations", torch.zeros_like(nxt["reward"])),
        ]
        values = torch.cat([c.to(torch.float64) for c in cols], -1)  # [B, T, 4]
        done = nxt["done"].squeeze(-1)
        terminated = nxt["terminated"].squeeze(-1)
        finished: list[dict[str, float]] = []
        for t in range(values.shape[1]):
            self._sums += values[:, t]
            self._steps += 1
            for b in done[:, t].nonzero().flatten().tolist():
                ret, rate, refused, qos = self._sums[b].tolist()
                finished.append(
                    {
                        "return": ret,
                        "sum_rate": rate,
                        "refused": refused,
                        "qos_violations": qos,
                        "steps": int(self._steps[b]),
                        "arrived": bool(terminated[b, t]),
                    }
                )
            self._sums[done[:, t]] = 0.0
            self._steps[done[:, t]] = 0
        self.recent.extend(finished)
        return finished

    def recent_mean(self, key: str) -> float:
        """Mean of `key` over the recent window (nan when no episode finished yet)."""
        if not self.recent:
            return float("nan")
        return sum(e[key] for e in self.recent) / len(self.recent)


class CsvLog:
    """Append rows to a CSV file, writing the header on creation (resume appends)."""

    def __init__(self, path: Path, fields: list[str]) -> None:
        self.path, self.fields = path, fields
        new = not path.exists() or path.stat().st_size == 0
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = path.open("a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=fields, extrasaction="ignore")
        if new:
            self._writer.writeheader()

    def write(self, row: dict[str, Any]) -> None:
        self._writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        self._file.flush()

    def close(self) -> None:
        self._file.close()


@functools.cache
def _say_no_tensorboard() -> None:
    log.info("no TensorBoard curves: tensorboard is not installed (pip install 'risnoma[tensorboard]'); CSV only")


def tensorboard_logger(exp_name: str, log_dir: Path) -> Logger | None:
    """torchrl's `TensorboardLogger`, writing event files under `log_dir/exp_name`, when tensorboard
    is installed (the `risnoma[tensorboard]` extra); else None, said once in the log."""
    try:
        import tensorboard  # noqa: F401  (torch.utils.tensorboard needs it; torchrl's module imports without)
        from torchrl.record.loggers import TensorboardLogger
    except ImportError:
        _say_no_tensorboard()
        return None
    return TensorboardLogger(exp_name, log_dir=str(log_dir))


def log_scalars(logger: Logger, row: dict[str, Any], names: Iterable[str], step: int) -> None:
    """The finite numbers of `row` under `names` as scalars at `step` (a name not yet measured is skipped)."""
    for name in names:
        value = row.get(name)
        if isinstance(value, (int, float)) and math.isfinite(value):
            logger.log_scalar(name, float(value), step=step)


def close_loggers(loggers: Iterable[Logger]) -> None:
    """Flush and close the files torchrl's loggers hold (TensorBoard's writer keeps up to 2 minutes unwritten)."""
    for logger in loggers:
        close = getattr(logger.experiment, "close", None)
        if close is not None:
            close()
