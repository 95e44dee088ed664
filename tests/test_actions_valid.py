"""Every action the project produces is exactly one valid choice per branch, ties included.

Property tests over degenerate networks (all zero, equal advantages, huge weights), masks with
fully masked branches, and every producer: greedy, epsilon-greedy, the baselines. The env and the
conversions name the branch of an invalid action instead of failing in a gather; the loss's
double-DQN target takes one action per branch when the next state's values tie.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from risnoma.actors.room import RoomEnv, greedy_policy, random_policy, shortest_policy
from risnoma.actors.room.policies import rate_aware_policy
from risnoma.learner.loss import Learner
from risnoma.learner.synthetic import NVEC_DEFAULT as NVEC
from risnoma.learner.synthetic import OBS_DIM_DEFAULT as OBS
from risnoma.policy.actions import ActionError, allowed, indices_from_one_hot, one_hot_from_indices
from risnoma.policy.config import LearnerConfig
from risnoma.policy.network import MASKED_VALUE, BranchingQNet, make_explore_policy, make_q_policy
from risnoma.policy.room_config import RoomConfig

NETS = ("zero", "equal_advantages", "huge", "random")


def _net(kind: str, seed: int, dueling: bool = True) -> BranchingQNet:
    torch.manual_seed(seed)
    net = BranchingQNet(OBS, NVEC, (16,), dueling=dueling)
    with torch.no_grad():
        if kind == "zero":  # every value ties
            for p in net.parameters():
                p.zero_()
        elif kind == "equal_advantages":  # branch heads constant, V alone varies: ties in every branch
            net.heads.weight.zero_()
            net.heads.bias.fill_(3.0)
        elif kind == "huge":  # values far below MASKED_VALUE on some entries
            for p in net.parameters():
                p.mul_(1e6)
            net.heads.bias.copy_(-1e12 * torch.rand_like(net.heads.bias))
    return net


def _masks(n: int, seed: int, p_empty: float) -> torch.Tensor:
    """Random masks; each branch fully masked with probability p_empty."""
    gen = torch.Generator().manual_seed(seed)
    parts = []
    for size in NVEC:
        part = torch.rand(n, size, generator=gen) < 0.5
        empty = torch.rand(n, 1, generator=gen) < p_empty
        parts.append(part & ~empty)
    return torch.cat(parts, -1)


def _assert_valid(action: torch.Tensor, mask: torch.Tensor) -> None:
    assert set(action.unique().tolist()) <= {0, 1}
    for d, (part, m) in enumerate(
        zip(action.split(list(NVEC), -1), allowed(mask, NVEC).split(list(NVEC), -1), strict=True)
    ):
        assert bool((part.sum(-1) == 1).all()), f"branch {d} without exactly one choice"
        assert not bool((part.bool() & ~m).any()), f"branch {d}: a masked choice taken"
    index = indices_from_one_hot(action, NVEC)
    assert bool(((index >= 0) & (index < torch.tensor(NVEC))).all())


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    kind=st.sampled_from(NETS),
    seed=st.integers(0, 10_000),
    p_empty=st.sampled_from([0.0, 0.2, 1.0]),
    eps=st.sampled_from([0.0, 0.5, 1.0]),
    dueling=st.booleans(),
)
def test_every_learned_action_is_one_valid_choice_per_branch(kind, seed, p_empty, eps, dueling) -> None:
    n = 64
    mask = _masks(n, seed, p_empty)
    td = TensorDict(
        observation=torch.randn(n, OBS, generator=torch.Generator().manual_seed(seed)), action_mask=mask, batch_size=[n]
    )
    q_policy = make_q_policy(_net(kind, seed, dueling))
    greedy = q_policy(td.clone())
    _assert_valid(greedy["action"], mask)
    # Every chosen entry's value lies above MASKED_VALUE: no masked entry won a branch.
    assert bool((greedy["action_value"][greedy["action"].bool()] > MASKED_VALUE).all())
    explore, _ = make_explore_policy(q_policy, q_policy[-1].spec["action"], eps_init=eps, eps_end=eps)
    _assert_valid(explore(td.clone())["action"], mask)


def test_ties_go_to_the_lowest_index_deterministically() -> None:
    mask = torch.ones(5, sum(NVEC), dtype=torch.bool)
    mask[:, 2] = False  # branch 0's entry 2 masked: the tie among the rest goes to entry 0
    mask[1, :2] = False  # room 1: entries 0 and 1 masked: it goes to entry 3
    td = TensorDict(observation=torch.randn(5, OBS), action_mask=mask, batch_size=[5])
    policy = make_q_policy(_net("zero", 0))
    first = indices_from_one_hot(policy(td.clone())["action"], NVEC)
    assert first[:, 1:].eq(0).all() and first[0, 0] == 0 and first[1, 0] == 3
    assert torch.equal(first, indices_from_one_hot(policy(td.clone())["action"], NVEC))


def test_double_dqn_target_takes_one_action_when_next_values_tie() -> None:
    """Equal advantages: q_d = V/D + 0 on every entry. torchrl's own QValueModule would mark every
    tied entry and the target would sum them (n_d times the value); ours takes one per branch."""
    n = 16
    learner = Learner(LearnerConfig(algo="d3qn", hidden=(16,), gamma=0.9), OBS, NVEC)
    with torch.no_grad():
        learner.net.heads.weight.zero_()
        learner.net.heads.bias.zero_()
        learner.net.value.weight.zero_()
        learner.net.value.bias.fill_(2.0)  # every q_d = 2 / D, joint Q = 2
    learner.loss.target_value_network_params.update_(learner.loss.value_network_params.data)
    mask = torch.ones(n, sum(NVEC), dtype=torch.bool)
    batch = TensorDict(
        {
            "observation": torch.randn(n, OBS),
            "action_mask": mask,
            "action": one_hot_from_indices(torch.zeros(n, len(NVEC), dtype=torch.long), NVEC),
            "next": {
                "observation": torch.randn(n, OBS),
                "action_mask": mask,
                "reward": torch.ones(n, 1),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        batch_size=[n],
    )
    prio = learner.priorities(batch)
    # target = 1 + 0.9 * 2 = 2.8, Q(s, a) = 2: |TD| = 0.8 (the summed ties would give far more)
    assert torch.allclose(prio, torch.full((n,), 0.8), atol=1e-5), prio


@pytest.mark.parametrize("make", [random_policy, shortest_policy, greedy_policy, rate_aware_policy])
def test_baselines_act_validly_in_the_env(make) -> None:
    room = RoomConfig(elements=20)
    env = RoomEnv(room, batch_size=[4], seed=3)
    policy = make(room)
    if hasattr(policy, "bind"):
        policy.bind(env)
    td = env.reset()
    for _ in range(5):
        td = policy(td)
        nvec = room.nvec
        a = td["action"]
        for part in a.split(list(nvec), -1):
            assert bool((part.sum(-1) == 1).all())
        td = env.step(td)["next"]


def test_env_names_the_branch_of_an_invalid_action() -> None:
    room = RoomConfig(elements=20)
    env = RoomEnv(room, batch_size=[2], seed=0)
    td = env.reset()
    index = torch.zeros(2, len(room.nvec), dtype=torch.long)
    action = one_hot_from_indices(index, room.nvec)
    move0 = sum(room.nvec[: room.n_sub])  # first entry of robot 0's move branch
    action[1, move0 + 4] = 1  # two moves for robot 0 in room 1 (a tie's "1 + 4 = 5")
    td["action"] = action
    with pytest.raises(ActionError, match="move of robot 0"):
        env.step(td)
    with pytest.raises(ActionError, match=r"power of robot 1.*index 9"):
        bad = index.clone()
        bad[0, -1] = 9
        one_hot_from_indices(bad, room.nvec, [*["p"] * (len(room.nvec) - 1), "power of robot 1"])
    with pytest.raises(ActionError, match="no choice|choose 0"):
        indices_from_one_hot(torch.zeros(1, sum(room.nvec), dtype=torch.long), room.nvec)


def test_vectorised_branch_argmax_and_mask_opening_match_the_branch_loops() -> None:
    """BranchGreedy's one-pass argmax and the network's matmul mask opening give exactly what the
    per-branch loops give (torchrl's split/argmax/cat and `policy.actions.allowed`), ties included."""
    from torchrl.data import MultiOneHot

    from risnoma.policy.actions import allowed
    from risnoma.policy.network import BranchGreedy, BranchingQNet

    nvec = (8, 8, 5, 4, 1, 3)
    g = torch.Generator().manual_seed(0)
    values = torch.randint(0, 3, (64, sum(nvec)), generator=g).float()  # small integers: many ties
    greedy = BranchGreedy(action_space="mult_one_hot", var_nums=list(nvec), spec=MultiOneHot(nvec))
    loop = torch.cat([torch.nn.functional.one_hot(v.argmax(-1), v.shape[-1]) for v in values.split(nvec, -1)], -1)
    assert torch.equal(greedy._mult_one_hot(values), loop)
    net = BranchingQNet(5, nvec, (8,))
    mask = torch.rand(64, sum(nvec), generator=g) < 0.3  # some branches fully masked
    out = net(torch.randn(64, 5, generator=g), mask)
    assert torch.equal(out > MASKED_VALUE, allowed(mask, nvec))
