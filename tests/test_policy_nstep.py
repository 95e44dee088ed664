"""n-step transitions (`policy.nstep.NStepReturns`, torchrl's MultiStepTransform) against a
reference computed by hand from the same stream of steps: returns, bootstrap state, k and the
done keys of the window's last step."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from risnoma.policy.nstep import NStepReturns


def _step(t: int, reward: list[float], done: list[bool], terminated: list[bool]) -> TensorDict:
    b = len(reward)
    d = torch.tensor(done).unsqueeze(-1)
    return TensorDict(
        {
            "observation": torch.full((b, 1), float(t)),
            "action": torch.zeros(b, 3, dtype=torch.bool),
            "weights_version": torch.full((b,), t, dtype=torch.int64),
            "next": {
                "observation": torch.full((b, 1), t + 0.5),
                "action_mask": torch.ones(b, 3, dtype=torch.bool),
                "reward": torch.tensor(reward).unsqueeze(-1),
                "done": d,
                "terminated": torch.tensor(terminated).unsqueeze(-1) & d,
            },
        },
        batch_size=[b],
    )


def _reference(rewards, dones, terms, n, gamma, t, room):  # type: ignore[no-untyped-def]
    """What step t of `room` should become: (return, k, next observation, done, terminated)."""
    ret, k = 0.0, 0
    while k < n:
        ret += gamma**k * rewards[t + k][room]
        k += 1
        if dones[t + k - 1][room]:
            break
    last = t + k - 1
    return ret, k, last + 0.5, dones[last][room], dones[last][room] and terms[last][room]


def _run(rewards, dones, terms, n, gamma):  # type: ignore[no-untyped-def]
    ns = NStepReturns(n, gamma)
    return ns, [ns(_step(t, rewards[t], dones[t], terms[t])) for t in range(len(rewards))]


def test_three_step_returns_by_hand() -> None:
    """Two rooms, gamma 0.5: room 0 ends (terminal) at step 1, room 1 ends (truncated) at step 3."""
    rewards = [[1.0, 10.0], [2.0, 20.0], [4.0, 40.0], [8.0, 80.0], [16.0, 160.0]]
    dones = [[False, False], [True, False], [False, False], [False, True], [False, False]]
    terms = [[False, False], [True, False], [False, False], [False, False], [False, False]]
    ns, outs = _run(rewards, dones, terms, 3, 0.5)
    assert outs[:3] == [None, None, None] and ns.pending == 3  # the window fills first
    first, second = outs[3], outs[4]
    assert first is not None and second is not None
    torch.testing.assert_close(first["next", "reward"].flatten(), torch.tensor([1.0 + 0.5 * 2.0, 10.0 + 10.0 + 10.0]))
    assert first["steps_to_next_obs"].tolist() == [2, 3]
    assert first["next", "observation"].flatten().tolist() == [1.5, 2.5]
    assert first["next", "done"].flatten().tolist() == [True, False]
    assert first["next", "terminated"].flatten().tolist() == [True, False]  # room 0's end is terminal: no bootstrap
    assert first["observation"].flatten().tolist() == [0.0, 0.0] and first["weights_version"].tolist() == [0, 0]
    # Step 1: room 0 is its episode's last step (k = 1); room 1's window reaches its truncation.
    assert second["steps_to_next_obs"].tolist() == [1, 3]
    assert second["next", "done"].flatten().tolist() == [True, True]
    assert second["next", "terminated"].flatten().tolist() == [True, False]
    assert set(first.keys(include_nested=True, leaves_only=True)) == {
        "observation",
        "action",
        "weights_version",
        "steps_to_next_obs",
        ("next", "observation"),
        ("next", "action_mask"),
        ("next", "reward"),
        ("next", "done"),
        ("next", "terminated"),
        ("next", "original_reward"),
    }  # torchrl's own extras (gamma, nonterminal) do not travel; original_reward, r_t alone, does
    assert first["next", "original_reward"].flatten().tolist() == [1.0, 10.0]
    assert second["next", "original_reward"].flatten().tolist() == [2.0, 20.0]


def test_one_step_passes_through_at_once() -> None:
    ns = NStepReturns(1, 0.9)
    out = ns(_step(0, [1.0, 2.0], [False, True], [False, True]))
    assert out is not None and out["steps_to_next_obs"].tolist() == [1, 1] and ns.pending == 0
    assert out["next", "reward"].flatten().tolist() == [1.0, 2.0]
    assert out["next", "original_reward"].flatten().tolist() == [1.0, 2.0]


def test_n_below_one_is_refused() -> None:
    with pytest.raises(ValueError, match="n_steps"):
        NStepReturns(0, 0.9)


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 5),
    t_len=st.integers(1, 12),
    rooms=st.integers(1, 3),
    data=st.data(),
)
def test_n_step_transitions_match_the_reference(n: int, t_len: int, rooms: int, data: st.DataObject) -> None:
    """Any stream of rewards and episode ends (ends in a row, at the window's edges, every step)."""
    rewards = [[data.draw(st.floats(-5, 5)) for _ in range(rooms)] for _ in range(t_len + n)]
    dones = [[data.draw(st.booleans()) for _ in range(rooms)] for _ in range(t_len + n)]
    terms = [[data.draw(st.booleans()) for _ in range(rooms)] for _ in range(t_len + n)]
    gamma = 0.9
    _, outs = _run(rewards, dones, terms, n, gamma)
    lag = 0 if n == 1 else n
    for t in range(t_len):
        out = outs[t + lag]
        assert out is not None
        for room in range(rooms):
            ret, k, next_obs, done, term = _reference(rewards, dones, terms, n, gamma, t, room)
            assert out["observation"][room, 0] == float(t)
            assert out["steps_to_next_obs"][room] == k
            assert float(out["next", "reward"][room, 0]) == pytest.approx(ret, abs=1e-4)
            assert float(out["next", "original_reward"][room, 0]) == pytest.approx(rewards[t][room], abs=1e-6)
            assert float(out["next", "observation"][room, 0]) == next_obs
            assert bool(out["next", "done"][room, 0]) == done and bool(out["next", "terminated"][room, 0]) == term
