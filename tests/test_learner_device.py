"""`--device` (learner and actor): auto picks CUDA only when present, a missing GPU is a clear error, and the learner's
update, priorities, greedy action and checkpoint round trip are unchanged on the CPU path."""

from __future__ import annotations

from pathlib import Path

import forked
import pytest
import torch
from tensordict import TensorDict

from risnoma.learner.checkpoint import load_checkpoint, save_checkpoint
from risnoma.learner.loss import Learner
from risnoma.policy.config import LearnerConfig
from risnoma.policy.device import resolve_device

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker

NVEC = (4, 3)


def _batch(n: int = 16, obs: int = 6) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    choice = torch.stack([torch.randint(k, (n,), generator=g) for k in NVEC], 1)
    action = torch.cat([torch.nn.functional.one_hot(choice[:, i], k) for i, k in enumerate(NVEC)], 1).bool()
    mask = torch.ones(n, sum(NVEC), dtype=torch.bool)
    nxt = {
        "observation": torch.randn(n, obs, generator=g),
        "action_mask": mask,
        "reward": torch.randn(n, 1, generator=g),
        "done": torch.zeros(n, 1, dtype=torch.bool),
        "terminated": torch.zeros(n, 1, dtype=torch.bool),
    }
    return TensorDict(
        {"observation": torch.randn(n, obs, generator=g), "action_mask": mask, "action": action, "next": nxt},
        batch_size=[n],
    )


def test_resolve_device() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="choose auto, cpu"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device("cuda")


def test_learner_on_an_explicit_cpu_device_matches_the_default(tmp_path) -> None:
    cfg = LearnerConfig(hidden=(16,))
    a, b = Learner(cfg, 6, NVEC, seed=3), Learner(cfg, 6, NVEC, seed=3, device=torch.device("cpu"))
    ba, bb = _batch(), _batch()
    assert a.update(ba) == b.update(bb)
    assert torch.equal(ba["priority"], bb["priority"]) and ba["priority"].device.type == "cpu"
    save_checkpoint(tmp_path / "ck", b, {"updates": 1})
    c, _ = load_checkpoint(tmp_path / "ck", device="cpu")
    obs = _batch().exclude("action")
    assert torch.equal(c.act(obs.clone())["action"], b.act(obs.clone())["action"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU: the error cannot be shown")
def test_learner_role_refuses_cuda_without_a_gpu(tmp_path: Path) -> None:
    proc = forked.run(["learner", "--device", "cuda"], tmp_path / "learner.log", timeout=120)
    assert proc.returncode == 2 and "no CUDA device" in proc.output()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU: the error cannot be shown")
def test_actor_refuses_cuda_without_a_gpu_before_it_touches_the_bus(tmp_path: Path) -> None:
    proc = forked.run(["actor", "--device", "cuda", "--connect", "tcp/127.0.0.1:9"], tmp_path / "actor.log", 120)
    assert proc.returncode == 2 and "no CUDA device" in proc.output()
