"""What an actor sends, made from its rooms' steps: `Transitions` takes each step of the agent's
rooms and of the demonstration rooms, passes it through the n-step window (`policy.nstep`,
`[learner] n_steps`), gives it its Ape-X initial priority under the acting network (with
`[learner] demo_priority` added on demonstrations), the weights version that chose it and the
`demo` flag, and collects the result into batches of exactly `batch` transitions."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from risnoma.actors.actor_core import TransitionAccumulator
from risnoma.bus.wire.transition import DEMO_KEY, STEP_FIELDS, STEPS_KEY, as_transitions
from risnoma.policy.config import LearnerConfig
from risnoma.policy.network import BranchingQNet
from risnoma.policy.nstep import NStepReturns
from risnoma.policy.priorities import initial_priorities


class Transitions:
    """The transitions one actor makes (see the module docstring)."""

    def __init__(self, net: BranchingQNet, lcfg: LearnerConfig, gamma: float, batch: int) -> None:
        self.net, self.gamma = net, gamma
        self.device = next(net.parameters()).device  # the acting network stays where it was made
        self.nvec = tuple(net.nvec)
        self.demo_priority = lcfg.demo_priority  # DQfD's bonus on the demonstrations' initial priorities
        self.windows = {False: NStepReturns(lcfg.n_steps, gamma), True: NStepReturns(lcfg.n_steps, gamma)}
        self.acc = TransitionAccumulator(batch)
        self.versions: set[int] = set()  # the weights versions that chose the actions made so far
        self.demos = 0  # demonstration transitions made

    @torch.no_grad()
    def add(self, out: TensorDictBase, version: int, demo: bool = False) -> None:
        """One env step [B] (`step_and_maybe_reset`'s first output, with the policy's
        "action_value" or, for the planner's rooms, without) acted with weights `version`."""
        step = as_transitions(out, STEP_FIELDS).to(self.device)
        values = None if demo else out.get("action_value", None)  # the planner's rooms: the acting network's
        if values is None:  # (with `moves_first`, the allocation valued at the moves taken)
            values = self.net(step["observation"], step["action_mask"], step["action"])
        step.set("action_value", values)
        step.set("weights_version", torch.full(step.batch_size, version, dtype=torch.int64, device=step.device))
        self.versions.add(version)
        ready = self.windows[demo](step)  # the step n steps back, as an n-step transition (None: filling)
        if ready is None:
            return
        nxt = ready["next"]
        next_values = self.net(nxt["observation"], nxt["action_mask"])
        gamma = self.gamma ** ready[STEPS_KEY].to(torch.float32)  # n-step bootstraps with gamma ** k
        priority = initial_priorities(
            ready.pop("action_value"), ready["action"], nxt["reward"], nxt["terminated"], next_values, self.nvec, gamma
        )
        ready.set("priority", priority + self.demo_priority if demo else priority)
        ready.set(DEMO_KEY, torch.full(ready.batch_size, demo, dtype=torch.bool, device=ready.device))
        self.acc.add(ready.to("cpu"))  # what travels is encoded from host memory (a no-op on the CPU)
        if demo:
            self.demos += int(ready.batch_size[0])

    def ready(self) -> list[TensorDictBase]:
        """Every full batch made so far (`batch` transitions each)."""
        return self.acc.pop_ready()

    def unsent(self, envs: int, demo_envs: int) -> int:
        """What a stop leaves unsent: the unfinished batch and the steps still in the n-step windows."""
        return self.acc.pending + self.windows[False].pending * envs + self.windows[True].pending * demo_envs


__all__ = ["Transitions"]
