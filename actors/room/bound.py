"""An upper bound on the trajectory sum-rate of an endpoint set, whatever the policy.

The argument (mean fading, `RoomConfig.fading == "mean"`):
1. One robot alone at cell c gets at most C(c) = log2(1 + P g*(c) / sigma^2), with
   g*(c) = (|h_d(c)| + sum_m |h_m(c)|)^2 + nlos(c): no phase setting adds the direct path and the
   M sub-surface cascades more coherently than aligning them all (triangle inequality), and the
   NLOS power adds incoherently whatever the phases.
2. Per step, the sum-rate of X robots is at most max_i C(c_i): for NOMA with SIC in any decoding
   order and any power split, each term log2((S_k g_k + s^2) / (S_{k+1} g_k + s^2)) grows with
   g_k, so replacing every g_k by the largest telescopes to log2(1 + P g_max / s^2); OMA's shares
   sum to at most the same. And max_i C(c_i) <= sum_i C(c_i).
3. An episode lasts at most its horizon H steps, and each robot's positions form a walk from its
   start over free cells, one move (or a stay) per step. So the trajectory sum-rate is at most
   sum_i max over such walks w of sum_{t=1..H} C(w_t): a dynamic programme per robot, backwards
   over t on the room's move graph (`programme.rate_to_go` from V_0 = 0: no arrival constraint, a
   bound must hold for any rollout).
`tests/test_room_bound.py` checks that no rollout of any policy exceeds it.
"""

from __future__ import annotations

import numpy as np
import torch

from risnoma.actors.room.model import best_single_capacity
from risnoma.actors.room.programme import rate_to_go
from risnoma.policy.room_config import RoomConfig


def trajectory_upper_bound(config: RoomConfig, sets: np.ndarray, seed: int = 0) -> np.ndarray:
    """The bound of the module docstring for each endpoint set (S,), bit/s/Hz summed over steps."""
    from risnoma.actors.room.env import RoomEnv

    if config.fading != "mean":
        raise ValueError("the upper bound holds for mean fading only (sampled fading can exceed the mean gains)")
    sets = np.asarray(sets, dtype=np.float64)
    env = RoomEnv(config, batch_size=[len(sets)], seed=seed)
    env.assign_endpoints(sets)
    env.reset()
    geo = env.geometry
    capacity = torch.as_tensor(best_single_capacity(config))  # float64
    starts, horizons = env.pos.numpy(), env.horizon.numpy()
    bound = np.zeros(len(sets))
    walks = rate_to_go(capacity, geo.nx, geo.ny, torch.zeros(1, geo.n_cells, dtype=torch.float64), int(horizons.max()))
    for h, value in enumerate(walks, 1):  # V_h: the most rate of any walk of h moves from each cell
        rows = horizons == h
        bound[rows] = value[0].numpy()[starts[rows]].sum(1)
    return bound


__all__ = ["best_single_capacity", "trajectory_upper_bound"]
