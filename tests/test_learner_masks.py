"""Masked choices are never taken: greedy, epsilon-greedy, and the loss's target argmax."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import QValueModule

from risnoma.learner.loss import Learner
from risnoma.learner.synthetic import NVEC_DEFAULT as NVEC
from risnoma.learner.synthetic import random_batch, random_mask
from risnoma.policy.actions import indices_from_one_hot as branch_indices
from risnoma.policy.config import LearnerConfig
from risnoma.policy.network import BranchingQNet, make_explore_policy, make_q_policy

N_STATES = 4000


def _biased_net(seed: int = 0) -> BranchingQNet:
    """A network whose unmasked argmax is often a masked entry (large random head biases)."""
    torch.manual_seed(seed)
    net = BranchingQNet(23, NVEC, (32,), dueling=True)
    with torch.no_grad():
        net.heads.bias.copy_(10 * torch.randn_like(net.heads.bias))
    return net


def _violations(action: torch.Tensor, mask: torch.Tensor) -> int:
    """Chosen entries outside the mask, plus branches without exactly one choice."""
    outside = (action.bool() & ~mask).sum()
    not_one = sum(int((part.sum(-1) != 1).sum()) for part in action.split(list(NVEC), -1))
    return int(outside) + not_one


def _states(n: int, seed: int) -> TensorDictBase:
    gen = torch.Generator().manual_seed(seed)
    return random_batch(n, generator=gen).select("observation", "action_mask")


def test_the_unmasked_argmax_would_violate() -> None:
    """Without masks this network picks masked entries (so the tests below can fail)."""
    net = _biased_net()
    td = _states(N_STATES, 1)
    q = net.q_values(td["observation"])
    greedy = torch.cat([torch.nn.functional.one_hot(p.argmax(-1), p.shape[-1]) for p in q.split(list(NVEC), -1)], -1)
    assert _violations(greedy, td["action_mask"]) > 100


def test_greedy_never_masked() -> None:
    policy = make_q_policy(_biased_net())
    td = policy(_states(N_STATES, 2))
    assert _violations(td["action"], td["action_mask"]) == 0


@pytest.mark.parametrize("eps", [1.0, 0.5])
def test_epsilon_greedy_never_masked(eps: float) -> None:
    q_policy = make_q_policy(_biased_net())
    policy, egreedy = make_explore_policy(q_policy, q_policy[-1].spec["action"], eps_init=eps, eps_end=eps)
    td = _states(N_STATES, 3)
    with set_exploration_type(ExplorationType.RANDOM):
        out = policy(td.clone())
    greedy = q_policy(td.clone())["action"]
    assert _violations(out["action"], out["action_mask"]) == 0
    # exploration did act: a share of the actions differs from greedy, roughly eps
    changed = (out["action"] != greedy).any(-1).float().mean()
    assert 0.5 * eps < float(changed) <= 1.0


def test_branch_indices_round_trip() -> None:
    td = make_q_policy(_biased_net())(_states(50, 4))
    index = branch_indices(td["action"], NVEC)
    assert index.shape == (50, len(NVEC))
    for d, part in enumerate(td["action"].split(list(NVEC), -1)):
        assert torch.equal(part.argmax(-1), index[:, d])


def test_all_masked_branch_is_treated_as_free() -> None:
    net = _biased_net()
    mask = random_mask(8, NVEC)
    mask[:, :8] = False  # the first phase branch has nothing allowed
    td = make_q_policy(net)(_states(8, 5).set("action_mask", mask))
    first = td["action"][:, :8]
    assert torch.equal(first.sum(-1), torch.ones(8, dtype=first.dtype))
    assert torch.isfinite(td["chosen_action_value"]).all()


@pytest.mark.parametrize("algo", ["d3qn", "dqn"])
def test_target_argmax_never_masked(algo: str) -> None:
    """Capture every argmax the loss takes (online on s' for double, target on s' for max)."""
    learner = Learner(LearnerConfig(algo=algo, hidden=(32,)), 23, NVEC)
    with torch.no_grad():
        learner.net.heads.bias.copy_(10 * torch.randn_like(learner.net.heads.bias))
    seen: list[tuple[torch.Tensor, torch.Tensor]] = []

    def hook(module: torch.nn.Module, args: tuple, output: TensorDictBase) -> None:
        seen.append((output["action"].clone(), output["action_mask"].clone()))

    qvalue = next(m for m in learner.policy.modules() if isinstance(m, QValueModule))
    handle = qvalue.register_forward_hook(hook)
    try:
        batch = random_batch(N_STATES, generator=torch.Generator().manual_seed(6))
        learner.loss(batch)
    finally:
        handle.remove()
    next_masks = batch["next", "action_mask"]
    on_next = [(a, m) for a, m in seen if torch.equal(m, next_masks)]
    assert on_next, "the loss never evaluated the next state"
    for action, mask in on_next:
        assert _violations(action, mask) == 0
