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
   over t on the room's move graph (no arrival constraint: a bound must hold for any rollout).
`tests/test_room_bound.py` checks that no rollout of any policy exceeds it.
"""

from __future__ import annotations

import numpy as np

from risnoma.actors.room.model import best_single_capacity
from risnoma.policy.room_config import RoomConfig


def walk_values(capacity: np.ndarray, neighbours: np.ndarray, free: np.ndarray, steps: int) -> np.ndarray:
    """V(c) = max over walks of `steps` moves from c of the sum of `capacity` at the cells reached
    (the start not counted), for every cell; moves to -1 (outside) or obstacles are not walks."""
    stay_or_move = np.where(neighbours >= 0, neighbours, np.arange(len(capacity))[:, None])  # (n, 5)
    valid = (neighbours >= 0) & free[np.clip(neighbours, 0, None)]
    value = np.zeros(len(capacity))
    for _ in range(steps):
        gain = np.where(valid, capacity[stay_or_move] + value[stay_or_move], -np.inf)
        value = gain.max(1)
    return value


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
    capacity = best_single_capacity(config)
    free = geo.free.reshape(-1)
    starts, horizons = env.pos.numpy(), env.horizon.numpy()
    bound = np.zeros(len(sets))
    for h in np.unique(horizons):
        value = walk_values(capacity, geo.neighbours, free, int(h))
        rows = horizons == h
        bound[rows] = value[starts[rows]].sum(1)
    return bound


__all__ = ["best_single_capacity", "walk_values", "trajectory_upper_bound"]
