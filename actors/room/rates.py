"""Exact rates of one room state, from Python (`evaluate`) and from the shell (`risnoma room rates`).

This is the plain single-room reference (numpy, loops over robots and orders); the batched env
computes the same numbers with `RoomModel`, and the tests hold the two to each other.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from risnoma.actors.room.channel import ChannelTables
from risnoma.actors.room.geometry import Geometry
from risnoma.actors.room.noma import best_order, noma_rates, oma_rates, permutations, powers_from_levels
from risnoma.policy.room_config import RoomConfig


@dataclass
class RateResult:
    """Channel gains G_i, rates R_i (bit/s/Hz), the decoding order used and the sum-rate."""

    gains: list[float]
    rates: list[float]
    order: list[int]
    sum_rate: float

    def to_dict(self) -> dict:
        return asdict(self)


class RoomReference:
    """Geometry and channel tables of one configuration, for repeated single-room evaluations."""

    def __init__(self, config: RoomConfig) -> None:
        self.config = config
        self.geometry = Geometry(config)
        self.tables = ChannelTables.build(config, self.geometry)

    def evaluate_cells(
        self,
        cells: np.ndarray,
        phases: np.ndarray,
        levels: np.ndarray,
        order: str | Sequence[int] = "optimal",
        rng: np.random.Generator | None = None,
    ) -> RateResult:
        c = self.config
        x = c.robots
        if c.ris_enabled and c.phase_mode == "fixed":
            phases = np.zeros_like(phases)
        sampled = rng if c.fading == "sampled" else None
        gains = self.tables.gains(cells, phases, c.n_phases, sampled)
        if c.access == "oma":
            rates, used = oma_rates(gains, c.power_w, c.noise_w), np.arange(x)
        else:
            powers = powers_from_levels(np.asarray(levels, float), c.power_w)
            if isinstance(order, str) and order == "optimal":
                used, rates = best_order(gains, powers, c.noise_w)
            elif isinstance(order, str) and order == "fixed":
                used = np.arange(x)
                rates = noma_rates(gains, powers, used, c.noise_w)
            elif isinstance(order, str) and order == "random":
                used = permutations(x)[(rng or np.random.default_rng()).integers(len(permutations(x)))]
                rates = noma_rates(gains, powers, used, c.noise_w)
            else:
                used = np.asarray(order, dtype=np.int64)
                if sorted(used.tolist()) != list(range(x)):
                    raise ValueError(f"order {list(used)} is not a permutation of 0..{x - 1}")
                rates = noma_rates(gains, powers, used, c.noise_w)
        return RateResult(
            [float(v) for v in gains], [float(v) for v in rates], [int(v) for v in used], float(np.sum(rates))
        )


def evaluate(
    config: RoomConfig,
    positions: Sequence[Sequence[float]],
    phases: Sequence[int],
    power_levels: Sequence[int],
    order: str | Sequence[int] = "optimal",
) -> RateResult:
    """Exact gains and rates of one room state (room.md sections 3-4).

    Args:
        config: the room.
        positions: X (x, y) positions in metres; each must be in the room and not in an obstacle.
        phases: M phase indices in [0, 2^B0).
        power_levels: X power levels in [0, a).
        order: "optimal", "fixed", "random" or an explicit permutation (first decoded first).
    Raises:
        ValueError naming what is wrong.
    """
    ref = RoomReference(config)
    if len(positions) != config.robots:
        raise ValueError(f"expected {config.robots} positions, got {len(positions)}")
    cells = np.array([ref.geometry.cell_of(float(x), float(y)) for x, y in positions])
    phases_a = np.asarray(phases, dtype=np.int64)
    levels_a = np.asarray(power_levels, dtype=np.int64)
    if phases_a.shape != (config.n_sub,) or (phases_a < 0).any() or (phases_a >= config.n_phases).any():
        raise ValueError(f"phases must be {config.n_sub} integers in [0, {config.n_phases}), got {list(phases)}")
    if levels_a.shape != (config.robots,) or (levels_a < 0).any() or (levels_a >= config.power_levels).any():
        raise ValueError(
            f"power levels must be {config.robots} integers in [0, {config.power_levels}), got {list(power_levels)}"
        )
    return ref.evaluate_cells(cells, phases_a, levels_a, order)


__all__ = ["RateResult", "RoomReference", "evaluate"]
