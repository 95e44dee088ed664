"""Random but valid learner inputs (masks with at least one choice per branch, actions inside
their masks), for tests and benchmarks that run without the simulator."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict

NVEC_DEFAULT: tuple[int, ...] = (8, 8, 8, 8, 5, 5, 5, 4, 4, 4)
OBS_DIM_DEFAULT = 23


def random_mask(
    batch: int, nvec: Sequence[int], p: float = 0.6, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Bool [batch, sum(nvec)]: each entry allowed with probability p, one forced per branch."""
    parts = []
    for n in nvec:
        part = torch.rand(batch, n, generator=generator) < p
        forced = torch.randint(0, n, (batch,), generator=generator)
        part[torch.arange(batch), forced] = True
        parts.append(part)
    return torch.cat(parts, -1)


def random_action(mask: torch.Tensor, nvec: Sequence[int], generator: torch.Generator | None = None) -> torch.Tensor:
    """Long multi one-hot drawn uniformly inside `mask`, per branch."""
    parts = []
    for part in mask.split(list(nvec), -1):
        index = torch.multinomial(part.float(), 1, generator=generator).squeeze(-1)
        parts.append(torch.nn.functional.one_hot(index, part.shape[-1]))
    return torch.cat(parts, -1)


def random_batch(
    batch: int,
    nvec: Sequence[int] = NVEC_DEFAULT,
    obs_dim: int = OBS_DIM_DEFAULT,
    p_done: float = 0.1,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """A transition batch with the keys `Learner.update` reads."""
    mask = random_mask(batch, nvec, generator=generator)
    done = torch.rand(batch, 1, generator=generator) < p_done
    out = TensorDict(
        {
            "observation": torch.randn(batch, obs_dim, generator=generator),
            "action_mask": mask,
            "action": random_action(mask, nvec, generator=generator),
            "next": {
                "observation": torch.randn(batch, obs_dim, generator=generator),
                "action_mask": random_mask(batch, nvec, generator=generator),
                "reward": torch.randn(batch, 1, generator=generator),
                "done": done,
                "terminated": done.clone(),
            },
        },
        batch_size=[batch],
    )
    out["next", "original_reward"] = out["next", "reward"].clone()  # one-step transitions: r_t is the reward
    return out
