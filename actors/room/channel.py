"""The channel of room.md sections 2-3: path loss, Rician LOS/NLOS, blockage, the RIS cascade.

Everything that depends only on a robot's cell is precomputed once per cell, so a step costs a
gather and a length-M complex dot product per robot:

    H_i = sum_m e^{j theta_m} a[c, m] + mu_l[c]        (LOS part; a = K_sub mu_h,m mu_g,m)
    G_i = |H_i|^2 + nlos[c]                             (mean model, room.md section 3)

where nlos[c] = K_sub M (|mu_h|^2 s_g + s_h |mu_g|^2 + s_h s_g) + s_l. The sampled model adds
CN(0, nlos_sub) per sub-surface and CN(0, s_l) for the direct link before taking |.|^2, so that
its expectation is the mean model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from risnoma.actors.room.geometry import Geometry, segment_blocked
from risnoma.policy.room_config import RoomConfig


def _link(
    distance: np.ndarray | np.floating,
    exponent: float,
    blocked: np.ndarray,
    config: RoomConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """LOS amplitude and NLOS power of a link (room.md section 2)."""
    gain = 10 ** (config.path_loss_db / 10) * distance ** (-exponent)
    gain = np.where(blocked, gain * 10 ** (-config.blockage_loss_db / 10), gain)
    k = np.where(blocked, 0.0, config.rician_open)
    return np.sqrt(gain * k / (k + 1)), gain / (k + 1)


def subsurface_centres(config: RoomConfig) -> np.ndarray:
    """Sub-surface centres on a line along x through the RIS centre, spaced K_sub lambda / 2: (M, 3)."""
    m = np.arange(config.n_sub) - (config.n_sub - 1) / 2
    spacing = config.sub_elements * config.wavelength / 2
    centres = np.tile(np.asarray(config.ris, float), (config.n_sub, 1))
    centres[:, 0] += m * spacing
    return centres


@dataclass
class ChannelTables:
    """Per-cell channel quantities (flat cell index), numpy complex128 / float64."""

    cascade: np.ndarray  # (n_cells, M) complex: K_sub mu_h,m mu_g,m (zero without RIS)
    direct: np.ndarray  # (n_cells,) complex: mu_l
    nlos: np.ndarray  # (n_cells,) float: total NLOS power of the mean model
    nlos_sub: np.ndarray  # (n_cells,) float: NLOS power of one sub-surface's cascade
    nlos_direct: np.ndarray  # (n_cells,) float: s_l
    blocked_ap: np.ndarray  # (n_cells,) bool: AP-robot link blocked
    blocked_ris: np.ndarray  # (n_cells,) bool: RIS-robot link blocked
    ap_ris_blocked: bool

    @classmethod
    def build(cls, config: RoomConfig, geometry: Geometry | None = None) -> ChannelTables:
        geo = geometry or Geometry(config)
        lam = config.wavelength
        robots = geo.robot_points()
        ap = np.asarray(config.ap, float)
        ris = np.asarray(config.ris, float)
        blocked_ap = geo.blocked_from(config.ap)
        blocked_ris = geo.blocked_from(config.ris)
        # Direct link AP-robot.
        d_l = np.linalg.norm(robots - ap, axis=1)
        amp_l, s_l = _link(d_l, config.gamma_ap_robot, blocked_ap, config)
        direct = amp_l * np.exp(-2j * np.pi * d_l / lam)
        ap_ris_blocked = segment_blocked(ap, ris, geo.boxes)
        if not config.ris_enabled:
            zeros = np.zeros(geo.n_cells)
            return cls(
                np.zeros((geo.n_cells, config.n_sub), complex),
                direct,
                s_l,
                zeros,
                s_l,
                blocked_ap,
                blocked_ris,
                ap_ris_blocked,
            )
        # AP-RIS and RIS-robot: path loss and blockage from the RIS centre, phases from each
        # sub-surface centre (room.md section 3).
        subs = subsurface_centres(config)
        amp_h, s_h = _link(np.linalg.norm(ris - ap), config.gamma_ap_ris, np.asarray(ap_ris_blocked), config)
        d_h = np.linalg.norm(subs - ap, axis=1)  # (M,)
        mu_h = amp_h * np.exp(-2j * np.pi * d_h / lam)
        amp_g, s_g = _link(np.linalg.norm(robots - ris, axis=1), config.gamma_ris_robot, blocked_ris, config)
        d_g = np.linalg.norm(robots[:, None, :] - subs[None, :, :], axis=2)  # (n_cells, M)
        mu_g = amp_g[:, None] * np.exp(-2j * np.pi * d_g / lam)
        cascade = config.sub_elements * mu_h[None, :] * mu_g
        nlos_sub = config.sub_elements * (amp_h**2 * s_g + s_h * amp_g**2 + s_h * s_g)
        nlos = config.n_sub * nlos_sub + s_l
        return cls(cascade, direct, nlos, nlos_sub, s_l, blocked_ap, blocked_ris, ap_ris_blocked)

    def gains(
        self, cells: np.ndarray, phases: np.ndarray, n_phases: int, rng: np.random.Generator | None = None
    ) -> np.ndarray:
        """G_i for robots at flat `cells` (X,) with phase indices `phases` (M,); rng -> sampled model."""
        theta = np.exp(2j * np.pi * np.asarray(phases) / n_phases)
        h = self.cascade[cells] @ theta + self.direct[cells]
        if rng is None:
            return np.abs(h) ** 2 + self.nlos[cells]
        m = self.cascade.shape[1]
        noise_sub = _cn(rng, (len(cells), m)) * np.sqrt(self.nlos_sub[cells])[:, None]
        h = h + noise_sub @ theta + _cn(rng, len(cells)) * np.sqrt(self.nlos_direct[cells])
        return np.abs(h) ** 2


def _cn(rng: np.random.Generator, shape) -> np.ndarray:
    """Unit-power circularly symmetric complex Gaussian."""
    return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / np.sqrt(2)


__all__ = ["ChannelTables", "subsurface_centres"]
