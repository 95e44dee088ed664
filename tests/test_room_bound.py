"""The trajectory sum-rate upper bound (`actors.room.bound`): no rollout of any policy exceeds it,
on several schemes, and every step's sum-rate stays under the best single-robot capacity."""

from __future__ import annotations

import numpy as np
import pytest

from risnoma.actors.room import endpoint_sets, run_episodes
from risnoma.actors.room.bound import trajectory_upper_bound
from risnoma.actors.room.env import RoomEnv
from risnoma.actors.room.model import best_single_capacity
from risnoma.actors.room.policies import POLICIES
from risnoma.learner.evaluate import learned_policy
from risnoma.learner.loss import Learner
from risnoma.policy.config import LearnerConfig
from risnoma.policy.room_config import RoomConfig


@pytest.mark.parametrize("scheme", ["RIS-NOMA", "RIS-OMA", "RIS-Random-NOMA", "Without-RIS-NOMA"])
def test_no_rollout_exceeds_the_bound(scheme: str) -> None:
    room = RoomConfig(elements=10, scheme=scheme)
    sets = endpoint_sets(room, 5, seed=7)
    bound = trajectory_upper_bound(room, sets)
    capacity = best_single_capacity(room)
    geo = RoomEnv(room, batch_size=[1]).geometry
    policies = {name: make(room) for name, make in POLICIES.items()}
    policies["learned"] = learned_policy(Learner(LearnerConfig(hidden=(16,)), room.obs_dim, room.nvec, seed=1))
    best = np.zeros(len(sets))
    for name, policy in policies.items():
        reports = run_episodes(room, policy, sets, seed=3)
        for k, r in enumerate(reports):
            assert r.sum_rate <= bound[k] + 1e-6, (scheme, name, k, r.sum_rate, bound[k])
            best[k] = max(best[k], r.sum_rate)
            for pos, rates in zip(r.positions[1:], r.rates, strict=True):  # every step: sum-rate <= max_i C(cell_i)
                cells = [geo.cell_of(x, y) for x, y in pos]
                assert sum(rates) <= max(capacity[c] for c in cells) + 1e-6, (scheme, name, k)
    assert np.all(np.isfinite(bound)) and np.all(bound >= best)


def test_sampled_fading_is_refused() -> None:
    with pytest.raises(ValueError, match="mean fading"):
        trajectory_upper_bound(RoomConfig(elements=10, fading="sampled"), np.zeros((1, 3, 4)))


def test_rate_aware_arrives_and_collects_more_rate_than_shortest() -> None:
    """The planner that plans for rate: every robot on time, and more trajectory sum-rate than the
    shortest paths on the same sets (the default room), still under the bound."""
    room = RoomConfig()
    sets = endpoint_sets(room, 3, seed=1234)
    aware = run_episodes(room, POLICIES["rate-aware"](room), sets, seed=0)
    shortest = run_episodes(room, POLICIES["shortest"](room), sets, seed=0)
    assert all(r.arrived for r in aware)
    assert sum(r.sum_rate for r in aware) > 1.5 * sum(r.sum_rate for r in shortest)
    assert all(r.sum_rate <= b for r, b in zip(aware, trajectory_upper_bound(room, sets), strict=True))
