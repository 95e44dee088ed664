"""Room-steps per second of the batched `RoomEnv` vs a plain per-room numpy loop, one thread.

    python bench/env_throughput.py [--seconds 3] [--batches 1 64 1024]

Both step the same rooms with masked random actions: the batched env through torchrl's
`EnvBase.step` (specs, masks, rewards, partial resets), the loop through `RoomReference` (the
numpy single-room model) room by room. Prints a table and the ratios.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from risnoma.actors.room import RoomEnv, RoomReference
from risnoma.actors.room.geometry import STAY
from risnoma.actors.room.policies import masked_uniform, one_hot_action
from risnoma.policy.room_config import RoomConfig


def batched(config: RoomConfig, b: int, seconds: float) -> float:
    env = RoomEnv(config, batch_size=[b], seed=0)
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        td["action"] = one_hot_action(masked_uniform(td["action_mask"], config.nvec, gen), config.nvec)
        _, td = env.step_and_maybe_reset(td)
        steps += b
    return steps / (time.perf_counter() - start)


def per_room_loop(config: RoomConfig, b: int, seconds: float) -> float:
    """The same rooms, one at a time, doing the same work as `RoomEnv._step` for each room:
    masks (room, obstacles, others, reachability), a masked random move per robot, conflicts,
    rates with the exhaustive NOMA order (numpy reference), reward, termination and reset."""
    ref = RoomReference(config)
    geo = ref.geometry
    rng = np.random.default_rng(0)
    x = config.robots
    free = geo.free.reshape(-1)
    starts = RoomEnv(config, batch_size=[1], seed=0).draw_endpoint_sets(b)

    def reset(r: int) -> dict:
        cells = [(geo.cell_of(s[0], s[1]), geo.cell_of(s[2], s[3])) for s in starts[r]]
        dists = [geo.geodesic(g) for _, g in cells]
        d = max(dist[s] for (s, _), dist in zip(cells, dists, strict=True))
        return {
            "pos": np.array([s for s, _ in cells]),
            "goal": np.array([g for _, g in cells]),
            "dist": dists,
            "t": 0,
            "n": d + int(np.ceil(config.horizon_slack * d)),
        }

    rooms = [reset(r) for r in range(b)]
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for r in range(b):
            room = rooms[r]
            pos, left = room["pos"], room["n"] - room["t"] - 1
            moves = np.zeros(x, dtype=np.int64)
            for i in range(x):
                target = geo.neighbours[pos[i]]
                ok = (target >= 0) & free[np.maximum(target, 0)] & ~np.isin(target, np.delete(pos, i))
                ok &= room["dist"][i][np.maximum(target, 0)] <= left
                ok[STAY] |= not ok.any()
                moves[i] = rng.choice(np.flatnonzero(ok))
            target = geo.neighbours[pos, moves]
            refused = np.array([moves[i] != STAY and (target[i] in np.delete(target, i)) for i in range(x)])
            room["pos"] = pos = np.where(refused, pos, target)
            res = ref.evaluate_cells(
                pos, rng.integers(0, config.n_phases, config.n_sub), rng.integers(0, config.power_levels, x)
            )
            _ = (
                res.sum_rate
                - config.qos_penalty * sum(max(0.0, config.qos - v) for v in res.rates)
                - config.refused_penalty * refused.sum()
            )
            room["t"] += 1
            if (pos == room["goal"]).all() or room["t"] >= room["n"]:
                rooms[r] = reset(r)
            steps += 1
    return steps / (time.perf_counter() - start)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=2.0, help="wall time per measurement")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024], help="rooms per env")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds; the median of each is reported")
    args = p.parse_args()
    torch.set_num_threads(1)
    config = RoomConfig()
    loops: list[float] = []
    rates: dict[int, list[float]] = {b: [] for b in args.batches}
    for _ in range(args.rounds):  # interleaved, so that load from other processes hits both alike
        loops.append(per_room_loop(config, 64, args.seconds))
        for b in args.batches:
            rates[b].append(batched(config, b, args.seconds))
    loop = float(np.median(loops))
    print(
        f"per-room numpy loop: {loop:,.0f} room-steps/s (median of {args.rounds}; walked over 64 rooms: a "
        f"loop's cost per room-step does not depend on how many rooms it walks, so it is the baseline for every B)\n"
    )
    print(f"{'B':>6} {'batched room-steps/s':>22} {'x loop':>8}")
    for b in args.batches:
        rate = float(np.median(rates[b]))
        print(f"{b:>6} {rate:>22,.0f} {rate / loop:>8.1f}")


if __name__ == "__main__":
    main()
