"""Exploration modes: per-branch epsilon-greedy re-draws branches on their own, always inside the
mask; the joint mode (torchrl's EGreedyModule) re-draws whole actions; configs refuse a bad mode."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import MultiOneHot
from torchrl.envs.utils import ExplorationType, set_exploration_type

from risnoma.actors.config import ActorConfig
from risnoma.bus.role.options import ConfigFileError, from_table
from risnoma.learner.synthetic import random_mask
from risnoma.policy.actions import allowed, indices_from_one_hot
from risnoma.policy.explore import BranchEGreedyModule
from risnoma.policy.network import BranchingQNet, make_explore_policy, make_q_policy

NVEC = (8, 8, 5, 5, 5, 4, 4, 4)  # K = 10 (M = 2 phase branches), X = 3 robots
OBS = 12


def _policy(mode: str, eps: float, seed: int = 0):  # type: ignore[no-untyped-def]
    torch.manual_seed(seed)
    q_policy = make_q_policy(BranchingQNet(OBS, NVEC, hidden=(32,)))
    explore, module = make_explore_policy(q_policy, MultiOneHot(list(NVEC)), eps, eps, 1, mode=mode)
    return q_policy, explore, module


def _states(n: int, seed: int, mask: torch.Tensor | None = None) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    mask = random_mask(n, NVEC, generator=gen) if mask is None else mask.expand(n, -1).clone()
    return TensorDict(observation=torch.randn(n, OBS, generator=gen), action_mask=mask, batch_size=[n])


def _act(mode: str, eps: float, td: TensorDict, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """(explored, greedy) branch indices [n, D] of the same states."""
    q_policy, explore, _ = _policy(mode, eps)
    greedy = q_policy(td.clone())["action"]
    torch.manual_seed(seed)
    with set_exploration_type(ExplorationType.RANDOM):
        action = explore(td.clone())["action"]
    return indices_from_one_hot(action, NVEC), indices_from_one_hot(greedy, NVEC)


def _inside(index: torch.Tensor, mask: torch.Tensor) -> bool:
    opened = allowed(mask, NVEC)
    starts = torch.tensor([sum(NVEC[:d]) for d in range(len(NVEC))])
    return bool(opened.gather(-1, index + starts).all())


def test_eps_one_draws_every_branch_inside_its_mask_and_covers_it() -> None:
    mask = torch.ones(sum(NVEC), dtype=torch.bool)
    mask[[0, 3, 9, 16, 17]] = False  # a few entries of branches 0, 1 and 2 masked
    td = _states(4000, 2, mask)
    index, _ = _act("branch", 1.0, td)
    assert _inside(index, td["action_mask"])
    opened = allowed(mask[None], NVEC)[0]
    for d, part in enumerate(opened.split(list(NVEC))):
        counts = torch.bincount(index[:, d], minlength=NVEC[d]).float()
        assert torch.equal(counts > 0, part), f"branch {d}: drawn {counts.tolist()}, allowed {part.tolist()}"
        expected = len(index) / int(part.sum())
        assert bool(((counts[part] - expected).abs() < 0.2 * expected).all()), f"branch {d}: {counts.tolist()}"


def test_eps_one_stays_inside_random_masks() -> None:
    td = _states(2000, 3)
    index, _ = _act("branch", 1.0, td)
    assert _inside(index, td["action_mask"])


@pytest.mark.parametrize("mode", ["branch", "joint"])
def test_eps_zero_is_greedy(mode: str) -> None:
    index, greedy = _act(mode, 0.0, _states(500, 4))
    assert torch.equal(index, greedy)


def test_branch_mode_re_draws_branches_on_their_own() -> None:
    eps, n = 0.3, 5000
    index, greedy = _act("branch", eps, _states(n, 5, torch.ones(sum(NVEC), dtype=torch.bool)), seed=6)
    differ = index != greedy  # [n, D]
    expected = eps * sum((k - 1) / k for k in NVEC) / len(NVEC)  # a re-draw lands on the greedy entry 1/k of the time
    assert abs(float(differ.float().mean()) - expected) < 0.015
    per_row = differ.sum(-1)
    assert float((per_row == 1).float().mean()) > 0.15  # one branch explored, the others greedy
    assert float((per_row == 0).float().mean()) > 0.05 and bool((per_row >= 3).any())


def test_joint_mode_re_draws_whole_actions() -> None:
    """The contrast: a joint re-draw changes most branches at once (it matches greedy on a branch
    only 1/k of the time), so a row with one or two changed branches is all but impossible."""
    index, greedy = _act("joint", 0.3, _states(5000, 5, torch.ones(sum(NVEC), dtype=torch.bool)), seed=6)
    per_row = (index != greedy).sum(-1)
    assert 0.2 < float((per_row > 0).float().mean()) < 0.4
    assert not bool(((per_row >= 1) & (per_row <= 2)).any())


def test_a_fully_masked_branch_is_opened() -> None:
    mask = torch.ones(sum(NVEC), dtype=torch.bool)
    mask[16:21] = False  # branch 2 (a move branch of 5) has nothing allowed
    index, _ = _act("branch", 1.0, _states(1000, 7, mask))
    assert set(index[:, 2].tolist()) == set(range(5))


def test_draw_without_the_opened_mask_still_gives_one_choice_per_branch() -> None:
    module = BranchEGreedyModule(MultiOneHot(list(NVEC)), 1.0, 1.0, action_mask_key="action_mask")
    mask = random_mask(300, NVEC, generator=torch.Generator().manual_seed(8))
    mask[:100, :8] = False  # raw mask, branch 0 closed
    index = indices_from_one_hot(module.draw(mask), NVEC)  # raises unless exactly one 1 per branch
    assert _inside(index, mask)


@pytest.mark.parametrize("eps", [1.0, 0.4])
def test_branch_mode_on_the_room_never_picks_a_masked_action(eps: float) -> None:
    from risnoma.actors.room import RoomEnv
    from risnoma.policy.room_config import RoomConfig

    room = RoomConfig.from_dict({})
    env = RoomEnv(room, batch_size=[16], seed=1)
    torch.manual_seed(0)
    policy, _ = make_explore_policy(
        make_q_policy(BranchingQNet(room.obs_dim, room.nvec, (32,))), env.action_spec, eps, eps, 1, mode="branch"
    )
    td, restricted = env.reset(), 0
    with torch.no_grad():
        for _ in range(60):
            td = policy(td)
            restricted += int((~td["action_mask"]).any(-1).sum())
            indices_from_one_hot(td["action"], room.nvec)  # exactly one choice per branch
            assert not bool((td["action"].bool() & ~allowed(td["action_mask"], room.nvec)).any())
            _, td = env.step_and_maybe_reset(td)
    assert restricted > 0, "no masked entries met: the test would not catch a violation"


def test_module_has_the_egreedy_interface() -> None:
    q_policy, explore, module = _policy("branch", 1.0)
    assert isinstance(module, BranchEGreedyModule)
    module.eps.fill_(0.0)  # how the trainer sets it
    td = _states(200, 9)
    with set_exploration_type(ExplorationType.RANDOM):
        assert torch.equal(explore(td.clone())["action"], q_policy(td.clone())["action"])
    annealed = BranchEGreedyModule(MultiOneHot(list(NVEC)), 1.0, 0.1, annealing_num_steps=10)
    annealed.step(5)
    assert float(annealed.eps) == pytest.approx(0.55)
    annealed.step(100)
    assert float(annealed.eps) == pytest.approx(0.1)
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # evaluation: no exploration
        module.eps.fill_(1.0)
        assert torch.equal(explore(td.clone())["action"], q_policy(td.clone())["action"])


def test_unknown_mode_is_refused() -> None:
    with pytest.raises(ValueError, match="explore mode"):
        _policy("per-branch", 0.1)


def test_actor_config_refuses_a_bad_explore() -> None:
    assert ActorConfig(explore="branch").explore == "branch"
    with pytest.raises(ValueError, match="explore"):
        ActorConfig(explore="greedy")  # type: ignore[arg-type]
    with pytest.raises(ConfigFileError, match=r"\[actor\]: explore must be one of 'joint', 'branch'; got 'greedy'"):
        from_table(ActorConfig, {"explore": "greedy"}, "actor")
