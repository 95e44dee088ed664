"""Learner updates/s on the CPU and, when there is one, on CUDA, measured side by side in one run.

    python bench/device_throughput.py [--seconds 5] [--batches 128 1024]

The same D3QN update (`Learner.update`: sample batch moved to the device, loss, backward, Adam,
target update, priorities back on the CPU) on a random batch shaped like the default room's,
one CPU thread. The batch starts in (pinned, for CUDA) CPU memory each time, as a sample batch
from the replay does. Prints a table and the CUDA/CPU ratio, or says that no GPU was there.
The room simulator (`RoomEnv`) runs on the CPU only: bench/env_throughput.py measures it.
"""
from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from risnoma.actors.room import RoomConfig
from risnoma.learner.loss import Learner
from risnoma.policy.config import LearnerConfig


def batch(room: RoomConfig, n: int) -> TensorDict:
    nvec = room.nvec
    choice = torch.stack([torch.randint(k, (n,)) for k in nvec], 1)
    action = torch.cat([torch.nn.functional.one_hot(choice[:, i], k) for i, k in enumerate(nvec)], 1).bool()
    mask = torch.ones(n, sum(nvec), dtype=torch.bool)
    nxt = {"observation": torch.randn(n, room.obs_dim), "action_mask": mask, "reward": torch.randn(n, 1),
           "done": torch.zeros(n, 1, dtype=torch.bool), "terminated": torch.zeros(n, 1, dtype=torch.bool)}
    return TensorDict({"observation": torch.randn(n, room.obs_dim), "action_mask": mask, "action": action,
                       "next": nxt, "priority_weight": torch.ones(n)}, batch_size=[n])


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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--batches", type=int, nargs="+", default=[128, 1024])
    args = p.parse_args()
    torch.set_num_threads(1)
    cuda = torch.cuda.is_available()
    print(f"torch {torch.__version__}; CUDA: {torch.cuda.get_device_name(0) if cuda else 'not available on this machine'}")
    print(f"{'batch':>6} {'cpu upd/s':>10} {'cuda upd/s':>11} {'cuda/cpu':>9}")
    for n in args.batches:
        cpu = updates_per_s("cpu", n, args.seconds)
        gpu = updates_per_s("cuda", n, args.seconds) if cuda else None
        print(f"{n:>6} {cpu:>10.1f} {gpu if gpu is not None else float('nan'):>11.1f} "
              f"{gpu / cpu if gpu is not None else float('nan'):>9.2f}")
    if not cuda:
        print("no GPU here: only the CPU column was measured (run this on a machine with CUDA for the ratio)")


if __name__ == "__main__":
    main()
