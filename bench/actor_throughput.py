"""The actor's transitions/s against the raw simulator's room-steps/s, side by side, one thread.

    python bench/actor_throughput.py [--seconds 10] [--rooms 16 64]

Raw: `RoomEnv` stepped with masked random actions (as bench/env_throughput.py). Actor: the real
`actors.actor.Actor` step loop (epsilon-greedy forward of the D3QN network, the env step, the
next state's values and Ape-X initial priorities, batching, safetensors encoding, the outbox and
a Zenoh put) on a session of its own that reaches no one, so the bus costs only the put. Prints
both rates and the ratio actor/raw per number of rooms (the goal is >= 0.5).
"""

from __future__ import annotations

import argparse
import threading
import time

import torch
import zenoh


def raw_rate(rooms: int, seconds: float) -> float:
    from env_throughput import batched  # bench/: the same measurement as env_throughput.py's

    from risnoma.policy.room_config import RoomConfig

    return batched(RoomConfig(), rooms, seconds)


def actor_rate(rooms: int, seconds: float) -> float:
    from risnoma.actors.actor import Actor, Args
    from risnoma.actors.config import ActorConfig
    from risnoma.bus.testing import plain_zenoh_config
    from risnoma.policy.config import LearnerConfig
    from risnoma.policy.room_config import RoomConfig

    with zenoh.open(plain_zenoh_config()) as session:
        args = Args(id="0", actor=ActorConfig(envs=rooms, outbox_batches=10**6))
        actor = Actor(args, RoomConfig(), LearnerConfig(), 0, session, threading.Event())
        actor.publisher = session.declare_publisher(actor.keys.transitions("0"))
        td = actor.env.reset()
        for _ in range(5):
            td = actor._step(td)
        start, steps0 = time.perf_counter(), actor.counts["env_steps"]
        while time.perf_counter() - start < seconds:
            td = actor._step(td)
        rate = (actor.counts["env_steps"] - steps0) / (time.perf_counter() - start)
        actor.publisher.undeclare()
    return rate


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rooms", type=int, nargs="+", default=[16, 64])
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"{'rooms':>6} {'raw steps/s':>12} {'actor tr/s':>11} {'actor/raw':>10}")
    for n in args.rooms:
        raw = raw_rate(n, args.seconds)
        act = actor_rate(n, args.seconds)
        print(f"{n:>6} {raw:>12.0f} {act:>11.0f} {act / raw:>10.2f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
