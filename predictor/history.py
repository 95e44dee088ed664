"""Mission histories: the two seeded generators, the 4N/N/N split and min-max normalisation.

A history is an array of shape (6N, X, 4): mission n gives robot i the endpoint pair
S_n,i = (x_start, y_start, x_goal, y_goal) in metres (paper, Section III-A, "Data Pre-processing").

Generators (predictor.md, "Data"):

* ``uniform``: independent uniform draws in the start and goal ranges, the paper's "randomly
  generate". Nothing can predict it; it is the control case.
* ``drift`` (default): every one of the 4X coordinate series c, of range [lo, hi] and width
  W = hi - lo, follows

      m_n = m_{n-1} + N(0, (0.02 W)^2), reflected into [lo + 0.25 W, hi - 0.25 W]  (wandering mean)
      a_n = 0.15 W * (1 + 0.8 tanh(4 (m_n - mid) / W))                            (non-linear amplitude)
      x_n = m_n + a_n sin(2 pi n / 7 + phi_c) + N(0, (0.05 W)^2),  clipped to [lo, hi]

  with m_0 uniform in the inner band and phi_c uniform in [0, 2 pi). The mean is a random walk
  (non-stationary), the period-7 term is what a model can learn, and its amplitude depends
  non-linearly on the wandering mean.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

Generator = Literal["uniform", "drift"]

#: The paper's ranges (Section IV): starts in [1, 7] x [5, 6) m, goals in [1.1, 6.9] x (0, 1] m.
START_BAND: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 7.0), (5.0, 6.0))
GOAL_BAND: tuple[tuple[float, float], tuple[float, float]] = ((1.1, 6.9), (0.0, 1.0))

PERIOD = 7  # missions, the drift generator's periodic term


def coordinate_ranges(start_band=START_BAND, goal_band=GOAL_BAND) -> np.ndarray:
    """Per-coordinate (lo, hi) for (x_start, y_start, x_goal, y_goal); shape (4, 2)."""
    return np.array([start_band[0], start_band[1], goal_band[0], goal_band[1]], dtype=np.float64)


def generate(
    generator: Generator,
    n: int,
    robots: int = 3,
    seed: int = 0,
    start_band=START_BAND,
    goal_band=GOAL_BAND,
) -> np.ndarray:
    """Generate a history of 6N missions.

    Args:
        generator: ``"uniform"`` or ``"drift"`` (see the module docstring for the recipe).
        n: the paper's unit N; the history holds 6N missions.
        robots: X, the number of robots.
        seed: seed of the numpy generator; the same seed gives the same history.
        start_band, goal_band: ((x_lo, x_hi), (y_lo, y_hi)) in metres.

    Returns:
        float64 array of shape (6N, X, 4) in metres.
    """
    if n < 2:
        raise ValueError(f"history unit N must be >= 2, got {n}")
    rng = np.random.default_rng(seed)
    ranges = coordinate_ranges(start_band, goal_band)
    lo = np.broadcast_to(ranges[:, 0], (robots, 4))
    hi = np.broadcast_to(ranges[:, 1], (robots, 4))
    length = 6 * n
    if generator == "uniform":
        return rng.uniform(lo, hi, size=(length, robots, 4))
    if generator == "drift":
        return _drift(rng, length, lo, hi)
    raise ValueError(f"unknown generator {generator!r} (expected 'uniform' or 'drift')")


def _drift(rng: np.random.Generator, length: int, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    width = hi - lo
    mid = (lo + hi) / 2
    inner_lo, inner_hi = lo + 0.25 * width, hi - 0.25 * width
    phase = rng.uniform(0.0, 2 * np.pi, size=lo.shape)
    mean = rng.uniform(inner_lo, inner_hi)
    out = np.empty((length, *lo.shape))
    for t in range(length):
        mean = mean + rng.normal(0.0, 0.02, size=lo.shape) * width
        # Reflect the walk at the inner band's edges so it keeps wandering inside it.
        mean = np.where(mean > inner_hi, 2 * inner_hi - mean, mean)
        mean = np.where(mean < inner_lo, 2 * inner_lo - mean, mean)
        amplitude = 0.15 * width * (1.0 + 0.8 * np.tanh(4.0 * (mean - mid) / width))
        value = mean + amplitude * np.sin(2 * np.pi * t / PERIOD + phase)
        out[t] = value + rng.normal(0.0, 0.05, size=lo.shape) * width
    return np.clip(out, lo, hi)


@dataclass(frozen=True)
class Split:
    """The paper's split of a 6N history (Algorithm 1, lines 2-3), as flat (T, 4X) series."""

    train: np.ndarray  # S_1 .. S_4N
    test: np.ndarray  # S_4N+1 .. S_5N
    ini: np.ndarray  # S_5N+1 .. S_6N, the input from which the final N pairs are predicted

    @property
    def n(self) -> int:
        """The unit N."""
        return len(self.test)


def split(history: np.ndarray) -> Split:
    """Split a (6N, X, 4) history into train (4N), test (N) and S_ini (N), flattened to (T, 4X)."""
    if history.ndim != 3 or history.shape[-1] != 4 or len(history) % 6:
        raise ValueError(f"history must have shape (6N, X, 4), got {history.shape}")
    n = len(history) // 6
    flat = history.reshape(len(history), -1)
    return Split(train=flat[: 4 * n], test=flat[4 * n : 5 * n], ini=flat[5 * n :])


@dataclass(frozen=True)
class MinMax:
    """Min-max normalisation, eq. (9), with S_min and S_max per coordinate column of the training part."""

    s_min: np.ndarray
    s_max: np.ndarray

    @classmethod
    def fit(cls, train: np.ndarray) -> MinMax:
        """Take S_min, S_max over the training part (columns: robot-major x0, y0, x1, y1)."""
        s_min, s_max = train.min(axis=0), train.max(axis=0)
        s_max = np.where(s_max > s_min, s_max, s_min + 1.0)  # a constant column maps to 0
        return cls(s_min=s_min, s_max=s_max)

    def forward(self, values: np.ndarray) -> np.ndarray:
        """Normalise: (S - S_min) / (S_max - S_min), eq. (9)."""
        return (values - self.s_min) / (self.s_max - self.s_min)

    def inverse(self, values: np.ndarray) -> np.ndarray:
        """Denormalise: S~ (S_max - S_min) + S_min, as in eqs. (12) and (ARIMA)."""
        return values * (self.s_max - self.s_min) + self.s_min
