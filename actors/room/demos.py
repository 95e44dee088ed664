"""Demonstration rooms: rooms the rate-aware planner steps (phases by coordinate ascent,
`RateAwarePolicy(quick=True)`), whose transitions are flagged `demo` for the learner's DQfD margin
loss. The actors (`[actor] demo_envs`) and the single-process trainer (`risnoma train
--demo-envs`) both step them beside their own rooms; the agent itself never acts on them.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from risnoma.actors.room.env import RoomEnv
from risnoma.actors.room.policies import RateAwarePolicy
from risnoma.bus.wire.transition import DEMO_KEY, STEP_FIELDS, as_transitions
from risnoma.policy.nstep import NStepReturns
from risnoma.policy.room_config import RoomConfig

SEED_OFFSET = 7919  # their rooms' seed, apart from the agent's rooms of the same process


class DemoRooms:
    """`n` rooms stepped by the planner, on the candidate `sets` when given (else uniform
    endpoints), with `uniform_share` of the episodes on uniform endpoints all the same; the
    planner's phases and powers by `allocation` (`RateAwarePolicy`: "search" or "strongest")."""

    def __init__(
        self,
        room: RoomConfig,
        n: int,
        seed: int,
        sets: np.ndarray | None = None,
        uniform_share: float = 0.0,
        allocation: str = "search",
    ) -> None:
        self.n = n
        self.env = RoomEnv(room, batch_size=[n], seed=seed + SEED_OFFSET)
        if sets is not None:
            self.env.set_endpoints(sets)
        self.env.uniform_share = uniform_share
        self.policy = RateAwarePolicy(room, quick=True, allocation=allocation).bind(self.env)
        self._td = self.env.reset()

    def set_endpoints(self, sets: np.ndarray | list) -> None:
        """The candidate sets episodes start from from now on (as `RoomEnv.set_endpoints`)."""
        self.env.set_endpoints(sets)

    @torch.no_grad()
    def step(self) -> TensorDictBase:
        """One step of every room: the env's step TensorDict (with the policy's "action", all of
        "next") for the caller that needs more than the transition's keys."""
        out, self._td = self.env.step_and_maybe_reset(self.policy(self._td))
        return out

    def transitions(self, steps: int = 1, nstep: NStepReturns | None = None) -> TensorDict | None:
        """The next `steps` steps of every room as transitions (a transition's step keys, `bus.wire.
        transition.STEP_FIELDS`) flagged `demo`: [steps * n]; through `nstep` when given (its
        n-step transitions, which lag it by n steps: None while its window fills)."""
        parts = [as_transitions(self.step(), STEP_FIELDS) for _ in range(steps)]
        if nstep is not None:
            parts = [ready for part in parts if (ready := nstep(part)) is not None]
        if not parts:
            return None
        batch = TensorDict.cat(parts) if len(parts) > 1 else parts[0]
        batch.set(DEMO_KEY, torch.ones(batch.shape, dtype=torch.bool))
        return batch
