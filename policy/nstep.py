"""n-step transitions from a stream of env steps, where transitions are made (actors, `risnoma train`).

`NStepReturns(n, gamma)` takes one step of B rooms at a time ([B] TensorDicts with a transition's
step keys, `bus.wire.transition.STEP_FIELDS`, and any others) and gives back, n steps later, the
[B] n-step transitions of the step it took n calls before: torchrl's `MultiStepTransform` (the
replay-buffer form of `MultiStep`, which keeps its window across calls) over a time dimension of
one. For each room and step t it writes

    next.reward          sum_{j<k} gamma^j r_{t+j}, k = min(n, steps to the episode's end)
    next.*               the state after step t+k-1 (observation, action mask, done, terminated)
    steps_to_next_obs    k: the target bootstraps with gamma ** k
    next.original_reward r_t alone (torchrl keeps it under this name)

Root keys (observation, action, the actor's action values) stay those of step t. torchrl leaves the
done keys of step t in place (they mark where a window stops); the transition needs those of step
t+k-1 (no bootstrap from a terminal state inside the window), so they travel through the window
under other names and are put back. With n = 1 a step passes through at once (k = 1).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import MultiStepTransform

from risnoma.bus.wire.transition import STEP_REWARD_KEY, STEPS_KEY, NestedKey

_CARRIED = (("done", "window_done"), ("terminated", "window_terminated"))  # next.<done key> -> next.<carried>
# written by torchrl, not a transition's
_TORCHRL_EXTRAS: tuple[NestedKey, ...] = ("gamma", "nonterminal")


class NStepReturns:
    """n-step returns over a stream of [B] steps (see the module docstring)."""

    def __init__(self, n: int, gamma: float) -> None:
        if n < 1:
            raise ValueError(f"n_steps must be >= 1, got {n}")
        self.n, self.gamma = n, gamma
        self._transform = MultiStepTransform(n, gamma) if n > 1 else None
        self._calls = 0  # steps taken: the window holds the last min(calls, n) of them

    def __call__(self, step: TensorDictBase) -> TensorDictBase | None:
        """The n-step transitions [B] of the step n calls before `step` (None while the first n
        steps fill the window); with n = 1, `step` itself with k = 1."""
        if self._transform is None:
            step.set(STEPS_KEY, torch.ones(step.batch_size, dtype=torch.int64, device=step.device))
            step.set(STEP_REWARD_KEY, step.get(("next", "reward")).clone())
            return step
        self._calls += 1
        window = step.unsqueeze(-1)  # [B, 1]: torchrl's time dimension last
        nxt = window.get("next")
        for key, carried in _CARRIED:
            nxt.set(carried, nxt.get(key).clone())
        out = self._transform.inv(window)
        if out is None:
            return None
        out = out.squeeze(-1)
        for key, carried in _CARRIED:
            out.set(("next", key), out.get(("next", carried)))
            out.del_(("next", carried))
        out.set(STEPS_KEY, out.get("steps_to_next_obs").reshape(out.batch_size).to(torch.int64))
        for extra in _TORCHRL_EXTRAS:
            if extra in out.keys(include_nested=True):
                out.del_(extra)
        return out

    @property
    def pending(self) -> int:
        """Steps per room taken but not yet given back (min(steps taken, n): torchrl's window holds
        the last n; 0 for n = 1): what a stop leaves unsent."""
        return 0 if self._transform is None else min(self._calls, self.n)


__all__ = ["NStepReturns"]
