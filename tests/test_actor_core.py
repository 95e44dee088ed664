"""Actor arithmetic: Ape-X epsilons, initial priorities, batching, episode sum-rates, masked exploration."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from risnoma.actors.actor_core import EpisodeStats, TransitionAccumulator
from risnoma.policy.priorities import MIN_PRIORITY, apex_epsilon, initial_priorities


@pytest.mark.parametrize(
    "index, n, expected", [(0, 1, 0.4), (0, 8, 0.4), (7, 8, 0.4**8), (3, 8, 0.4**4), (1, 3, 0.4**4.5), (2, 3, 0.4**8)]
)
def test_apex_epsilon_schedule(index: int, n: int, expected: float) -> None:
    assert apex_epsilon(0.4, index, n) == pytest.approx(expected, rel=1e-12)


def test_apex_epsilon_of_an_id_does_not_depend_on_how_many_actors_run() -> None:
    planned = [apex_epsilon(0.4, i, 8) for i in range(8)]
    assert planned[:2] == [0.4, 0.4**2]  # the first two of a 2-actor run: 0.4 and 0.16, not 0.4 and 0.4**8
    assert apex_epsilon(0.4, 11, 8) == planned[-1]  # ids from M on explore like the last planned one


def test_apex_epsilon_decreases_and_rejects_bad_input() -> None:
    eps = [apex_epsilon(0.4, i, 5) for i in range(5)]
    assert eps == sorted(eps, reverse=True) and eps[0] == 0.4
    with pytest.raises(ValueError):
        apex_epsilon(1.5, 0, 2)
    with pytest.raises(ValueError):
        apex_epsilon(0.4, -1, 2)


def test_initial_priorities_match_the_formula_by_hand() -> None:
    nvec = (3, 2)
    m = -1.0e9  # a masked entry
    action_value = torch.tensor([[1.0, 2.0, m, 0.5, -1.0], [0.0, -2.0, 3.0, m, 4.0], [5.0, 5.0, 5.0, 1.0, 1.0]])
    action = torch.tensor(
        [
            [0, 1, 0, 1, 0],  # Q = 2.0 + 0.5
            [0, 0, 1, 0, 1],  # Q = 3.0 + 4.0
            [1, 0, 0, 0, 1],
        ]
    )  # Q = 5.0 + 1.0
    next_values = torch.tensor(
        [
            [m, 0.3, 0.1, 2.0, m],  # max = 0.3 + 2.0 (masked entries ignored)
            [1.0, 1.0, 1.0, 1.0, 1.0],  # terminated: not used
            [-4.0, -3.0, m, -1.0, -2.0],
        ]
    )  # max = -3.0 - 1.0
    reward = torch.tensor([[1.0], [0.5], [10.0]])
    terminated = torch.tensor([[False], [True], [False]])
    gamma = 0.9
    got = initial_priorities(action_value, action, reward, terminated, next_values, nvec, gamma)
    expected = torch.tensor([abs(1.0 + gamma * 2.3 - 2.5), abs(0.5 - 7.0), abs(10.0 + gamma * -4.0 - 6.0)])
    assert got.dtype == torch.float32 and got.shape == (3,)
    torch.testing.assert_close(got, expected)


def test_initial_priorities_are_clamped_positive() -> None:
    nvec = (2,)
    got = initial_priorities(
        torch.tensor([[1.0, 0.0]]),
        torch.tensor([[1, 0]]),
        torch.tensor([1.0]),
        torch.tensor([True]),
        torch.zeros(1, 2),
        nvec,
        0.9,
    )
    assert got.item() == pytest.approx(MIN_PRIORITY)


def _step(n: int, start: int) -> TensorDict:
    idx = torch.arange(start, start + n)
    return TensorDict(
        {
            "observation": idx[:, None].float().expand(n, 3),
            "priority": idx.float() + 1,
            "next": {"reward": idx[:, None].float(), "done": (idx % 2 == 0)[:, None]},
        },
        [n],
    )


@pytest.mark.parametrize("rooms, size", [(4, 32), (3, 5), (16, 256), (7, 2)])
def test_accumulator_cuts_exact_batches_in_order(rooms: int, size: int) -> None:
    acc = TransitionAccumulator(size)
    got: list[TensorDict] = []
    steps = 20
    for s in range(steps):
        acc.add(_step(rooms, s * rooms))
        got += acc.pop_ready()
    assert all(b.batch_size == (size,) for b in got)
    assert len(got) == rooms * steps // size and acc.pending == rooms * steps - len(got) * size
    if got:
        assert torch.equal(
            torch.cat([b["next", "reward"] for b in got]).reshape(-1), torch.arange(len(got) * size).float()
        )
        assert torch.equal(torch.cat([b["priority"] for b in got]), torch.arange(len(got) * size).float() + 1)


def test_episode_stats_sum_rate_per_trajectory() -> None:
    stats = EpisodeStats(2, window=20)
    stats.update(torch.tensor([[1.0], [2.0]]), torch.tensor([[False], [False]]))
    assert stats.update(torch.tensor([[3.0], [4.0]]), torch.tensor([[True], [False]])) == 1
    stats.update(torch.tensor([[5.0], [6.0]]), torch.tensor([[False], [True]]))
    assert stats.episodes == 2 and list(stats.recent) == [4.0, 12.0] and stats.recent_mean() == 8.0


@pytest.mark.parametrize("eps", [1.0, 0.4, 0.0])
def test_explore_policy_never_picks_a_masked_action(eps: float) -> None:
    from risnoma.actors.room import RoomEnv
    from risnoma.policy.network import BranchingQNet, make_explore_policy, make_q_policy
    from risnoma.policy.room_config import RoomConfig

    room = RoomConfig.from_dict({})
    env = RoomEnv(room, batch_size=[16], seed=1)
    torch.manual_seed(0)
    net = BranchingQNet(room.obs_dim, room.nvec, (32,))
    policy, _ = make_explore_policy(make_q_policy(net), env.action_spec, eps, eps, 1)
    td = env.reset()
    restricted = 0
    with torch.no_grad():
        for _ in range(60):
            td = policy(td)
            mask = td["action_mask"]
            restricted += int((~mask).any(-1).sum())
            assert not bool((td["action"].bool() & ~mask).any()), "a masked entry was chosen"
            for part in td["action"].split(list(room.nvec), -1):
                assert bool((part.sum(-1) == 1).all())
            _, td = env.step_and_maybe_reset(td)
    assert restricted > 0, "no masked entries met: the test would not catch a violation"
