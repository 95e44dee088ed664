"""The room's physics for many rooms at once (torch): gains and rates from cells, phases, powers.

`RoomModel` holds the per-cell tables of `channel.py` as tensors, so that the env, the actors and
the baseline policies all compute rates the same way, vectorised over rooms and candidates.
"""

from __future__ import annotations

import numpy as np
import torch

from risnoma.actors.room.channel import ChannelTables
from risnoma.actors.room.geometry import Geometry
from risnoma.actors.room.noma import batched_noma_rates, oma_rates, permutations, powers_from_levels
from risnoma.policy.room_config import RoomConfig


class RoomModel:
    """Batched channel and NOMA model of one room configuration; its tables live on `device`, and
    every input (cells, phases, levels, an explicit order, the generator) must be on it too."""

    def __init__(
        self,
        config: RoomConfig,
        geometry: Geometry | None = None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
    ) -> None:
        self.config = config
        self.device = device = torch.device(device)
        self.geometry = geometry or Geometry(config)
        tables = ChannelTables.build(config, self.geometry)
        self.tables = tables
        cdtype = torch.complex128 if dtype == torch.float64 else torch.complex64
        self.cascade = torch.as_tensor(tables.cascade, dtype=cdtype, device=device)
        self.direct = torch.as_tensor(tables.direct, dtype=cdtype, device=device)
        self.nlos = torch.as_tensor(tables.nlos, dtype=dtype, device=device)
        self.nlos_sub_std = torch.as_tensor(np.sqrt(tables.nlos_sub), dtype=dtype, device=device)
        self.nlos_direct_std = torch.as_tensor(np.sqrt(tables.nlos_direct), dtype=dtype, device=device)
        self.perms = torch.as_tensor(permutations(config.robots), device=device)
        self.dtype = dtype
        self.noise = config.noise_w
        self.power = config.power_w
        angles = 2 * np.pi * np.arange(config.n_phases) / config.n_phases
        self.phasors = torch.polar(
            torch.ones(len(angles), dtype=dtype, device=device), torch.as_tensor(angles, dtype=dtype, device=device)
        )

    def gains(
        self, cells: torch.Tensor, phases: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """G_i of robots at flat `cells` (B, X) with phase indices `phases` (B, M): (B, X).

        With a generator, the sampled fading model draws the NLOS parts (room.md section 3).
        """
        theta = self.phasors[phases]  # (B, M)
        h = torch.einsum("bxm,bm->bx", self.cascade[cells], theta) + self.direct[cells]
        if generator is None:
            return h.abs() ** 2 + self.nlos[cells]
        b, x = cells.shape
        m = theta.shape[1]
        noise_sub = _cn((b, x, m), generator, self.dtype, self.device) * self.nlos_sub_std[cells].unsqueeze(-1)
        h = h + torch.einsum("bxm,bm->bx", noise_sub, theta)
        h = h + _cn((b, x), generator, self.dtype, self.device) * self.nlos_direct_std[cells]
        return h.abs() ** 2

    def rates(
        self,
        gains: torch.Tensor,
        levels: torch.Tensor,
        order: str | torch.Tensor = "optimal",
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-robot rates (B, X) and the decoding order used (B, X).

        Args:
            gains: (B, X) channel gains.
            levels: (B, X) power levels (ignored by OMA).
            order: "optimal" (exhaustive, ties to the first lexicographic order), "fixed",
                "random", or an explicit (X,) / (B, X) order tensor.
        """
        b, x = gains.shape
        if self.config.access == "oma":
            return oma_rates(gains, self.power, self.noise), torch.arange(x, device=gains.device).expand(b, x)
        powers = powers_from_levels(levels.to(gains.dtype), self.power)
        if isinstance(order, torch.Tensor):
            perms = order.reshape(-1, 1, x).expand(b, 1, x) if order.dim() == 1 else order.unsqueeze(1)
            return batched_noma_rates(gains, powers, perms, self.noise)[:, 0], perms[:, 0]
        if order == "fixed":
            perms = self.perms[:1]
        elif order == "random":
            pick = torch.randint(len(self.perms), (b,), generator=generator, device=gains.device)
            perms = self.perms[pick].unsqueeze(1)
        elif order == "optimal":
            perms = self.perms
        else:
            raise ValueError(f"unknown order {order!r}: optimal, fixed or random")
        all_rates = batched_noma_rates(gains, powers, perms, self.noise)  # (B, P, X)
        # argmax returns the first maximum: ties go to the first order in lexicographic order.
        best = all_rates.sum(-1).argmax(-1)
        rows = torch.arange(b, device=gains.device)
        return all_rates[rows, best], perms.expand(b, -1, -1)[rows, best]

    def evaluate(
        self,
        cells: torch.Tensor,
        phases: torch.Tensor,
        levels: torch.Tensor,
        order: str | torch.Tensor = "optimal",
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Gains, rates and order for a batch of room states."""
        gains = self.gains(cells, phases, generator if self.config.fading == "sampled" else None)
        rates, used = self.rates(gains, levels, order, generator)
        return gains, rates, used


def best_single_capacity(config: RoomConfig) -> np.ndarray:
    """C(c) = log2(1 + P g*(c) / sigma^2) for every cell (n_cells,), bit/s/Hz, -inf in obstacles:
    the rate of one robot alone at c with all the power and every path aligned, g*(c) =
    (|h_d(c)| + sum_m |h_m(c)|)^2 + nlos(c) (step 1 of `bound`'s argument; the planners' rate map)."""
    model = RoomModel(config, dtype=torch.float64)
    aligned = model.direct.abs() + model.cascade.abs().sum(1)
    gains = aligned**2 + model.nlos
    capacity = torch.log2(1 + config.power_w * gains / config.noise_w).numpy()
    return np.where(model.geometry.free.reshape(-1), capacity, -np.inf)


def _cn(
    shape: tuple[int, ...], generator: torch.Generator | None, dtype: torch.dtype, device: torch.device
) -> torch.Tensor:
    re = torch.randn(shape, generator=generator, dtype=dtype, device=device)
    im = torch.randn(shape, generator=generator, dtype=dtype, device=device)
    return torch.complex(re, im) / np.sqrt(2)


__all__ = ["RoomModel"]
