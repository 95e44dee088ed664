"""Updates per second of the D3QN learner, side by side with a plain torch double-DQN step.

Measurements on the same network shape (the default room: obs 23, nvec 8x4, 5x3, 4x3, trunk
256-256) and the same batch, one thread, side by side in one run:
- plain:   hand-written double-DQN step (3 forwards, Huber, weighted mean, backward, clip, Adam,
           Polyak update with foreach ops) on a fixed batch;
- torchrl: the step as it was: `DQNLoss(batch)` called as a module, for-loop Adam, torchrl's
           `SoftUpdate` (the reference `Learner.update` is tested against);
- step:    `Learner.update` on the same fixed batch (DQNLoss's loss in tensor ops, fused Adam,
           foreach soft update);
- full-torchrl / full: the whole D3QN update as training runs it: sample from the prioritized
           buffer, the step, priorities written back; before (torchrl step) and now.
Prints ms per update and the ratios plain/x (1.0 = as fast as plain torch); the goal is
plain/full >= 0.8. `--profile` prints the top of a cProfile of the full update.

    .venv/bin/python bench/learner_step.py [--iters 300] [--profile]
"""

from __future__ import annotations

import argparse
import copy
import cProfile
import pstats
import time

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from risnoma.learner.loss import Learner
from risnoma.learner.synthetic import NVEC_DEFAULT, OBS_DIM_DEFAULT, random_batch
from risnoma.policy.config import LearnerConfig
from risnoma.policy.network import BranchingQNet
from risnoma.replay.buffer import make_buffer
from risnoma.replay.config import ReplayConfig


class PlainDoubleDQN:
    """The reference: double DQN on a `BranchingQNet` in plain torch, no TensorDict."""

    def __init__(self, net: BranchingQNet, cfg: LearnerConfig) -> None:
        self.net, self.cfg = net, cfg
        self.target = copy.deepcopy(net).requires_grad_(False)
        self.params = list(net.parameters())
        self.target_params = list(self.target.parameters())
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.lr)
        self.nvec = list(net.nvec)

    def _pick(self, values: torch.Tensor, choice: torch.Tensor) -> torch.Tensor:
        return (values * choice).sum(-1)

    def _greedy(self, values: torch.Tensor) -> torch.Tensor:
        return torch.cat([F.one_hot(v.argmax(-1), v.shape[-1]) for v in values.split(self.nvec, -1)], -1).to(
            values.dtype
        )

    def step(self, b: dict[str, torch.Tensor]) -> torch.Tensor:
        pred = self._pick(self.net(b["obs"], b["mask"]), b["action"])
        with torch.no_grad():
            best = self._greedy(self.net(b["next_obs"], b["next_mask"]))
            boot = self._pick(self.target(b["next_obs"], b["next_mask"]), best)
            y = b["reward"] + self.cfg.gamma * (1.0 - b["terminated"]) * boot
        loss = F.smooth_l1_loss(pred, y, reduction="none")
        loss = (loss * b["weight"]).sum() / b["weight"].sum()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, self.cfg.grad_clip)
        self.optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(self.target_params, self.params, self.cfg.tau)
        return (pred - y).abs().detach()


class TorchrlStep:
    """The update as `Learner.update` did it before its tensor-op step: torchrl's `DQNLoss` module
    call, for-loop Adam, torchrl's `SoftUpdate` (nested-TensorDict lerp)."""

    def __init__(self, learner: Learner) -> None:
        self.learner = learner
        self.optimizer = torch.optim.Adam(learner.loss.parameters(), lr=learner.cfg.lr)
        self.soft = SoftUpdate(learner.loss, tau=learner.cfg.tau)

    def step(self, batch: TensorDict) -> None:
        loss = self.learner.loss(batch)["loss"]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.learner._params, self.learner.cfg.grad_clip)
        self.optimizer.step()
        self.soft.step()
        batch.set("priority", batch["td_error"].detach().clamp_min(0).sqrt().reshape(batch.shape))


def _plain_batch(td: TensorDict) -> dict[str, torch.Tensor]:
    return {
        "obs": td["observation"],
        "mask": td["action_mask"],
        "action": td["action"].float(),
        "next_obs": td["next", "observation"],
        "next_mask": td["next", "action_mask"],
        "reward": td["next", "reward"].squeeze(-1),
        "terminated": td["next", "terminated"].squeeze(-1).float(),
        "weight": td["priority_weight"],
    }


def _time(fn, iters: int, repeats: int = 5) -> float:
    """Best of `repeats` runs of iters/repeats calls, in ms per call (the least disturbed run:
    other processes share these cores)."""
    for _ in range(max(5, iters // 10)):
        fn()
    n = max(1, iters // repeats)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - start) / n)
    return best * 1e3


def bench(batch_size: int, iters: int, profile: bool) -> dict[str, float]:
    cfg = LearnerConfig()
    learner = Learner(cfg, OBS_DIM_DEFAULT, NVEC_DEFAULT, seed=0)
    buffer = make_buffer(ReplayConfig(batch_size=batch_size), seed=0)
    gen = torch.Generator().manual_seed(0)
    buffer.extend(random_batch(20_000, generator=gen))
    fixed = buffer.sample()
    plain = PlainDoubleDQN(BranchingQNet(OBS_DIM_DEFAULT, NVEC_DEFAULT, cfg.hidden, dueling=True), cfg)
    plain_batch = _plain_batch(fixed)

    before = TorchrlStep(Learner(cfg, OBS_DIM_DEFAULT, NVEC_DEFAULT, seed=0))

    def full() -> None:
        sample = buffer.sample()
        learner.update(sample)
        buffer.update_priority(sample["index"], sample["priority"])

    def full_torchrl() -> None:
        sample = buffer.sample()
        before.step(sample)
        buffer.update_priority(sample["index"], sample["priority"])

    result = {
        "plain": _time(lambda: plain.step(plain_batch), iters),
        "torchrl": _time(lambda: before.step(fixed.clone(False)), iters),
        "step": _time(lambda: learner.update(fixed.clone(False)), iters),
        "full-torchrl": _time(full_torchrl, iters),
        "full": _time(full, iters),
    }
    if profile:
        prof = cProfile.Profile()
        prof.runcall(lambda: [full() for _ in range(iters)])
        _print_profile(prof, batch_size, iters)
    return result


def _where(filename: str, name: str) -> str:
    """Which layer a profiled function belongs to."""
    if filename == "~":
        return "torch kernels (C)" if name.startswith("<method") or "torch" in name else "python builtins"
    for part in ("learner", "tensordict", "torchrl"):
        if f"/{part}/" in filename:
            return part if part != "learner" else "learner (ours)"
    if "/torch/" in filename:
        return "torch python (optim, autograd, nn)"
    return "other python"


def _print_profile(prof: cProfile.Profile, batch_size: int, iters: int) -> None:
    """Own time of the full update, grouped by layer, then the top functions."""
    stats = pstats.Stats(prof)
    groups: dict[str, float] = {}
    for (filename, _line, name), (_cc, _nc, tottime, _ct, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        key = _where(filename, name)
        groups[key] = groups.get(key, 0.0) + tottime
    total = sum(groups.values())
    print(
        f"--- full update, batch {batch_size}: own time by layer (under cProfile, {total / iters * 1e3:.2f} ms/update) ---"
    )
    for key, value in sorted(groups.items(), key=lambda kv: -kv[1]):
        print(f"  {key:<36} {value / iters * 1e3:7.3f} ms  {100 * value / total:5.1f}%")
    stats.sort_stats("tottime").print_stats(12)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iters", type=int, default=300, help="timed updates per measurement")
    parser.add_argument("--batches", type=int, nargs="+", default=[64, 256], help="batch sizes")
    parser.add_argument("--profile", action="store_true", help="print a cProfile of the full update")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"learner step, one thread, torch {torch.__version__}; ms per update (updates/s = 1000 / ms)")
    names = ["plain", "torchrl", "step", "full-torchrl", "full"]
    print(
        f"{'batch':>6} "
        + " ".join(f"{n:>12}" for n in names)
        + "   plain/x: "
        + " ".join(f"{n:>12}" for n in names[1:])
    )
    for batch_size in args.batches:
        r = bench(batch_size, args.iters, args.profile)
        print(
            f"{batch_size:>6} "
            + " ".join(f"{r[n]:>12.2f}" for n in names)
            + "            "
            + " ".join(f"{r['plain'] / r[n]:>12.2f}" for n in names[1:])
        )
    print(
        "plain/full = updates/s of the D3QN update as training runs it (sample, step, priorities) over a "
        "hand-written torch step on a fixed batch (goal >= 0.8); plain/full-torchrl is the same before"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
