"""Learner updates/s and room-steps/s on the CPU and, when there is one, on CUDA, side by side in one run.

    python bench/device_throughput.py [--seconds 5] [--batches 128 1024] [--rooms 16 1024]

The same D3QN update (`Learner.update`: sample batch moved to the device, loss, backward, Adam,
target update, priorities back on the CPU) on a random batch shaped like the default room's,
one CPU thread. The batch starts in (pinned, for CUDA) CPU memory each time, as a sample batch
from the replay does. The rooms: `RoomEnv(device=...)` stepped with masked random actions drawn
on the same device, as an actor with `device = "cuda"` does. Prints a table per part and the
CUDA/CPU ratios, or says that no GPU was there.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from risnoma.actors.room import RoomEnv
from risnoma.actors.room.policies import masked_uniform, one_hot_action
from risnoma.learner.loss import Learner
from risnoma.policy.config import LearnerConfig
from risnoma.policy.room_config import RoomConfig


def batch(room: RoomConfig, n: int) -> TensorDict:
    nvec = room.nvec
    choice = torch.stack([torch.randint(k, (n,)) for k in nvec], 1)
    action = torch.cat([torch.nn.functional.one_hot(choice[:, i], k) for i, k in enumerate(nvec)], 1).bool()
    mask = torch.ones(n, sum(nvec), dtype=torch.bool)
    nxt = {
        "observation": torch.randn(n, room.obs_dim),
        "action_mask": mask,
        "reward": torch.randn(n, 1),
        "done": torch.zeros(n, 1, dtype=torch.bool),
        "terminated": torch.zeros(n, 1, dtype=torch.bool),
    }
    return TensorDict(
        {
            "observation": torch.randn(n, room.obs_dim),
            "action_mask": mask,
            "action": action,
            "next": nxt,
            "priority_weight": torch.ones(n),
        },
        batch_size=[n],
    )


def updates_per_s(device: str, n: int, seconds: float) -> float:
    room = RoomConfig()
    learner = Learner(LearnerConfig(), room.obs_dim, room.nvec, device=device)
    source = batch(room, n)
    if device != "cpu":
        source = source.pin_memory()
    for _ in range(5):  # warm-up (CUDA kernels, allocator)
        learner.update(source.clone())
    if device != "cpu":
        torch.cuda.synchronize()
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        learner.update(source.clone())
        count += 1
    if device != "cpu":
        torch.cuda.synchronize()
    return count / (time.perf_counter() - start)


def room_steps_per_s(device: str, rooms: int, seconds: float) -> float:
    config = RoomConfig()
    env = RoomEnv(config, batch_size=[rooms], seed=0, device=device)
    gen = torch.Generator(device=device).manual_seed(0)
    td = env.reset()

    def step(td: TensorDict) -> TensorDict:
        td["action"] = one_hot_action(masked_uniform(td["action_mask"], config.nvec, gen), config.nvec)
        return env.step_and_maybe_reset(td)[1]

    for _ in range(5):
        td = step(td)
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        td = step(td)
        count += rooms
    if device != "cpu":
        torch.cuda.synchronize()
    return count / (time.perf_counter() - start)


def _row(label: int, cpu: float, gpu: float | None) -> str:
    nan = float("nan")
    return f"{label:>6} {cpu:>12.1f} {gpu if gpu is not None else nan:>12.1f} {gpu / cpu if gpu is not None else nan:>9.2f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--batches", type=int, nargs="+", default=[128, 1024])
    p.add_argument("--rooms", type=int, nargs="+", default=[16, 1024])
    args = p.parse_args()
    torch.set_num_threads(1)
    cuda = torch.cuda.is_available()
    print(
        f"torch {torch.__version__}; CUDA: {torch.cuda.get_device_name(0) if cuda else 'not available on this machine'}"
    )
    print(f"{'batch':>6} {'cpu upd/s':>12} {'cuda upd/s':>12} {'cuda/cpu':>9}")
    for n in args.batches:
        print(_row(n, updates_per_s("cpu", n, args.seconds), updates_per_s("cuda", n, args.seconds) if cuda else None))
    print(f"{'rooms':>6} {'cpu steps/s':>12} {'cuda steps/s':>12} {'cuda/cpu':>9}")
    for n in args.rooms:
        print(
            _row(
                n, room_steps_per_s("cpu", n, args.seconds), room_steps_per_s("cuda", n, args.seconds) if cuda else None
            )
        )
    if not cuda:
        print("no GPU here: only the CPU column was measured (run this on a machine with CUDA for the ratio)")


if __name__ == "__main__":
    main()
