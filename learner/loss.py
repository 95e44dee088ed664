"""The D3QN update: torchrl's `DQNLoss` on the branching network, Adam, a target updater.

`Learner` owns everything an update needs and nothing about where batches come from, so the
single-process trainer (batches from a local buffer) and the distributed learner (batches from
the replay service) call the same `update(batch)`.

A batch is a TensorDict [B] with "observation", "action_mask", "action" (multi one-hot),
("next", "observation" | "action_mask" | "reward" | "done" | "terminated") and optionally
"priority_weight" (importance weights; when present the loss is sum_i w_i l_i / sum_i w_i,
torchrl's weighted mean). After `update`, the batch holds "td_error" (torchrl's: the *squared*
TD error) and "priority" = |TD error|, the new priority to write back.

Target network: `SoftUpdate(tau)` every update, or `HardUpdate` configured so that the copy
happens every `hard_interval` updates (torchrl's HardUpdate copies every interval + 1 steps).

The step. `DQNLoss` defines the loss; `update` computes the same value in plain tensor ops on the
network, because on this small network the TensorDict work around the three forwards (clones,
`step_mdp`, three parameter swaps, the value estimator's lookups) cost as much as the arithmetic
(bench/learner_step.py). The target network is a second module whose tensors *are* the loss's
`target_value_network_params` (set once, no swap per step), the TD(0) target is torchrl's
`td0_return_estimate` with the loss's gamma, the distance torchrl's `distance_loss`, the argmax
the policy's own `BranchArgmax`. tests/test_learner_step.py checks loss, gradients and TD errors
against `self.loss(batch)` for every algo, loss function, with and without weights, on ties,
masks and terminal steps, and after soft and hard target updates. Adam is the fused kernel and
the soft update one foreach lerp over the same tensors torchrl's `SoftUpdate` lerps.
"""

from __future__ import annotations

import copy
import logging
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import MultiOneHot
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate, ValueEstimators
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value.functional import td0_return_estimate

from risnoma.bus.wire.transition import DEMO_KEY, PRIORITY_KEY, STEP_REWARD_KEY, STEPS_KEY
from risnoma.policy.config import LearnerConfig
from risnoma.policy.network import MASKED_VALUE, BranchArgmax, build_network, make_q_policy

log = logging.getLogger("risnoma.learner")


class FlatSoftUpdate(SoftUpdate):
    """torchrl's `SoftUpdate` (target <- target + (1 - eps) (source - target)), its step one
    foreach lerp over the flat lists of the same source and target tensors. torchrl's step lerps
    the nested TensorDicts, which costs ~0.4 ms of TensorDict work per update here against
    0.03 ms for the arithmetic; everything else (init, eps, state) is torchrl's."""

    def __init__(self, loss_module: DQNLoss, tau: float) -> None:
        super().__init__(loss_module, tau=tau)
        self._flat_sources: list[torch.Tensor] = []
        self._flat_targets: list[torch.Tensor] = []
        for key, source in self._sources.items():
            target = self._targets.get(f"target_{key}")
            for name, value in source.items(True, True):
                self._flat_sources.append(value.data)
                self._flat_targets.append(target.get(name).data)

    def step(self) -> None:
        torch._foreach_lerp_(self._flat_targets, self._flat_sources, 1 - self.eps)


class Learner:
    """Online network, target network, loss, optimiser and counters of one D3QN learner.

    Args:
        cfg: the learner's configuration (algo switches, sizes, rates).
        obs_dim: observation length.
        nvec: action branch sizes in branch order.
        seed: seeds the network's initial weights.
        cells: the room's (robots, nx, ny), `RoomConfig.cells`; needed by `cfg.cell_embedding`.
    """

    def __init__(
        self,
        cfg: LearnerConfig,
        obs_dim: int,
        nvec: tuple[int, ...],
        seed: int = 0,
        device: torch.device | str = "cpu",
        cells: tuple[int, int, int] | None = None,
    ) -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        self.obs_dim, self.nvec = int(obs_dim), tuple(int(n) for n in nvec)
        self.spec = MultiOneHot(self.nvec, device=self.device)
        with torch.random.fork_rng():  # built on the CPU, so a seed gives the same weights on every device
            torch.manual_seed(seed)
            self.net = build_network(cfg, self.obs_dim, self.nvec, cells).to(self.device)
        self.policy = make_q_policy(self.net, self.spec)
        self.loss = DQNLoss(
            self.policy,
            delay_value=True,
            double_dqn=cfg.double,
            action_space=self.spec,
            loss_function=cfg.loss_function,
        )
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
        # fused: one kernel over every parameter (the for-loop default costs 0.4 ms more per step here)
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr, fused=True)
        self.scheduler: torch.optim.lr_scheduler.LinearLR | None = None
        if cfg.lr_decay_updates > 0:
            self.scheduler = torch.optim.lr_scheduler.LinearLR(
                self.optimizer, start_factor=1.0, end_factor=cfg.lr_final, total_iters=cfg.lr_decay_updates
            )
        self.target_updater: SoftUpdate | HardUpdate
        if cfg.target_update == "soft":
            self.target_updater = FlatSoftUpdate(self.loss, tau=cfg.tau)
        else:
            self.target_updater = HardUpdate(self.loss, value_network_update_interval=max(0, cfg.hard_interval - 1))
        self._params = [p for p in self.loss.parameters() if p.requires_grad]
        # The target network as a module of its own, its tensors the loss's target parameters
        # (the updaters change those in place), so a step needs no parameter swap.
        self._target_net = copy.deepcopy(self.net).requires_grad_(False)
        self.loss.target_value_network_params["module", "0", "module"].to_module(self._target_net)
        # The greedy policy (`act`): the target network's by default (`LearnerConfig.greedy_net`).
        self._greedy = make_q_policy(self._target_net, self.spec) if cfg.greedy_net == "target" else self.policy
        self._argmax = BranchArgmax(self.nvec)
        self._gamma = self.loss.value_estimator.gamma
        self.updates = 0
        self.last_margin: torch.Tensor | None = None  # the last update's margin loss (demo_weight > 0)
        self.last_reward_loss: torch.Tensor | None = None  # and its step-reward loss (allocation_reward > 0)

    @property
    def cells(self) -> tuple[int, int, int] | None:
        """The room's (robots, nx, ny) the network's cell table indexes; None without one."""
        return self.net.cells

    def _here(self, td: TensorDictBase) -> TensorDictBase:
        """`td` on the learner's device (pinned CPU memory moves without blocking)."""
        return td if td.device == self.device else td.to(self.device, non_blocking=True)

    @torch.no_grad()
    def act(self, td: TensorDictBase) -> TensorDictBase:
        """Greedy masked action for the states in `td` (writes "action", on `td`'s device), by the
        network `LearnerConfig.greedy_net` names."""
        if self.device.type == "cpu":
            return self._greedy(td)
        td.set("action", self._greedy(self._here(td))["action"].to(td.device))
        return td

    def chosen_and_target(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """`DQNLoss`'s two sides on `batch` (on the learner's device): the chosen joint Q [B] (with
        its gradient) and its TD target [B] (without): r + gamma^k (1 - terminated) V', V' the
        target network's value at the online (double) or its own (plain) per-branch argmax, k the
        transition's "steps_to_next_obs" (n-step returns; 1 when absent)."""
        _, chosen, target, _ = self._values_chosen_target(batch)
        return chosen, target

    def _values_chosen_target(
        self, batch: TensorDictBase, step_reward: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """`chosen_and_target`, the online per-branch values at s [B, sum(nvec)] it took them from
        and, with `step_reward`, the step's reward [B] they predict (`values_and_step_reward`)."""
        nxt = batch.get("next")
        next_obs, next_mask = nxt.get("observation"), nxt.get("action_mask")
        action = batch.get("action")
        predicted = None
        if step_reward:
            values, predicted = self.net.values_and_step_reward(
                batch.get("observation"), batch.get("action_mask"), action
            )
        else:
            values = self.net(batch.get("observation"), batch.get("action_mask"), action)  # (moves_first: at its moves)
        chosen = (values * action.to(values.dtype)).sum(-1)
        with torch.no_grad():
            if self.cfg.double:  # the online argmax, valued by the target network (at the same moves)
                best = self._argmax(self.net.greedy_values(next_obs, next_mask))
                target_values = self._target_net(next_obs, next_mask, best)
            else:
                target_values = self._target_net.greedy_values(next_obs, next_mask)
                best = self._argmax(target_values)
            next_value = (target_values * best).sum(-1, keepdim=True)
            reward = nxt.get("reward")
            terminated = nxt.get("terminated", None)
            if terminated is None:  # torchrl's default: "done" stands for it
                terminated = nxt.get("done")
            steps = batch.get(STEPS_KEY, None)  # n-step transitions bootstrap with gamma ** k
            gamma = self._gamma if steps is None else self._gamma ** steps.reshape(reward.shape).to(reward.dtype)
            target = td0_return_estimate(gamma, next_value, reward, terminated).squeeze(-1)
        return values, chosen, target, predicted

    def margin_loss(self, values: torch.Tensor, action: torch.Tensor, demo: torch.Tensor) -> torch.Tensor:
        """DQfD's large-margin loss, per branch and summed over branches, averaged over the
        demonstrations (`demo` [B] bool; 0 without any): max_a (q_d(s, a) + margin [a != a_E]) -
        q_d(s, a_E), a_E the demonstrator's choice. Masked choices never win the max (their values
        are `MASKED_VALUE`); a branch whose demonstrated choice is masked is left out."""
        action = action.to(values.dtype)
        margined = values + self.cfg.demo_margin * (1.0 - action)
        best = torch.stack([part.max(-1).values for part in margined.split(self.nvec, -1)], -1)  # [B, D]
        taken = self.net.chosen_per_branch(values, action)  # [B, D]
        per_branch = (best - taken).masked_fill(taken <= MASKED_VALUE / 2, 0.0)
        demo = demo.reshape(-1).to(values.dtype)
        return (per_branch.sum(-1) * demo).sum() / demo.sum().clamp_min(1.0)

    def loss_value(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """`DQNLoss`'s loss on `batch` (`branch_loss = "bdq"`: BDQ's per-branch loss, which torchrl
        lacks: its `DQNLoss` regresses the sum of the branches only) and the TD error [B] (chosen -
        target, detached); with `demo_weight` > 0 and demonstrations in the batch, plus that times
        `margin_loss`; with `allocation_reward` > 0, plus that times the distance of the predicted
        step reward to the transition's own r_t (next.original_reward), weighted as the TD loss."""
        values, chosen, target, predicted = self._values_chosen_target(batch, self.cfg.allocation_reward > 0)
        self.last_margin = self.last_reward_loss = None
        if self.cfg.branch_loss == "bdq":  # each branch's Q, D q_d(s, a_d), regressed on y on its own
            branch_q = self.net.chosen_per_branch(values, batch.get("action")) * len(self.nvec)  # [B, D]
            per_item = distance_loss(branch_q, target.unsqueeze(-1).expand_as(branch_q), self.cfg.loss_function)
            per_item = per_item.mean(-1)
        else:
            per_item = distance_loss(chosen, target, self.cfg.loss_function)
        weights = batch.get("priority_weight", None)
        mean = (lambda v: v.mean()) if weights is None else (lambda v: (v * weights).sum() / weights.sum())  # noqa: E731
        loss = mean(per_item)
        if predicted is not None:
            step_reward = batch.get(STEP_REWARD_KEY).reshape(predicted.shape)
            self.last_reward_loss = mean(distance_loss(predicted, step_reward, self.cfg.loss_function))
            loss = loss + self.cfg.allocation_reward * self.last_reward_loss
        demo = batch.get(DEMO_KEY, None) if self.cfg.demo_weight > 0 else None
        if demo is not None:
            self.last_margin = self.margin_loss(values, batch.get("action"), demo)
            loss = loss + self.cfg.demo_weight * self.last_margin
        return loss, (chosen - target).detach()

    def with_demo_bonus(self, priority: torch.Tensor, demo: torch.Tensor | None) -> torch.Tensor:
        """`priority` [B] plus `LearnerConfig.demo_priority` on the demonstrations (`demo` [B] bool, or
        None: no demonstrations)."""
        if demo is None or self.cfg.demo_priority == 0:
            return priority
        return priority + self.cfg.demo_priority * demo.reshape(priority.shape).to(priority.dtype)

    @torch.no_grad()
    def priorities(self, batch: TensorDictBase) -> torch.Tensor:
        """|TD error| [B] of `batch` under the current networks, without a gradient step (what an
        actor sends as the initial priority of its transitions)."""
        chosen, target = self.chosen_and_target(self._here(batch))
        return (chosen - target).abs().reshape(batch.shape).to(batch.device)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One gradient step on `batch`; writes "td_error" (torchrl's: the squared TD error, [B, 1])
        and "priority" (|TD error|, plus `demo_priority` on demonstrations, [B]) into it.

        Returns:
            metrics: loss, mean |TD error|, gradient norm (before clipping).
        """
        work = self._here(batch)  # a CUDA learner: the batch moves once, the update stays on the GPU
        loss, td = self.loss_value(work)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.grad_clip > 0:
            grad_norm = torch.nn.utils.clip_grad_norm_(self._params, self.cfg.grad_clip)
        else:
            grad_norm = torch.zeros(())
        self.optimizer.step()
        if self.scheduler is not None:
            self.scheduler.step()
        self.target_updater.step()
        self.updates += 1
        td_abs = td.abs()
        batch.set("td_error", td.square().unsqueeze(-1).to(batch.device))
        batch.set(
            PRIORITY_KEY, self.with_demo_bonus(td_abs, work.get(DEMO_KEY, None)).reshape(batch.shape).to(batch.device)
        )
        out = {"loss": float(loss.detach()), "td_abs": float(td_abs.mean()), "grad_norm": float(grad_norm)}
        if self.last_margin is not None:
            out["margin_loss"] = float(self.last_margin.detach())
        if self.last_reward_loss is not None:
            out["reward_loss"] = float(self.last_reward_loss.detach())
        return out

    # --- state for checkpoints (tensors only; see learner.checkpoint) ---

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Online and target parameters and the flattened Adam state, as named tensors."""
        out = self.network_tensors()
        for i, state in self.optimizer.state_dict()["state"].items():
            for key, value in state.items():
                out[f"optim.{i}.{key}"] = torch.as_tensor(value)
        return out

    def state_meta(self) -> dict[str, Any]:
        """Counters and optimiser hyper-parameters (JSON-able)."""
        groups = self.optimizer.state_dict()["param_groups"]
        counter = getattr(self.target_updater, "counter", None)
        return {"updates": self.updates, "param_groups": groups, "hard_counter": counter}

    def network_tensors(self) -> dict[str, torch.Tensor]:
        """Online and target parameters as named tensors (`state_tensors` without the optimiser)."""
        out: dict[str, torch.Tensor] = {}
        for name, value in self.net.state_dict().items():
            out[f"online.{name}"] = value
        for name, value in self.loss.target_value_network_params.flatten_keys(".").items():
            out[f"target.{name}"] = value.data
        return out

    def load_networks(self, tensors: dict[str, torch.Tensor]) -> None:
        """Restore the online and target parameters of `state_tensors` / `network_tensors`."""
        online = {k[len("online.") :]: v for k, v in tensors.items() if k.startswith("online.")}
        missing, unexpected = self.net.load_state_dict(online, strict=False)
        if missing or unexpected:
            raise ValueError(f"checkpoint does not fit this network: missing {missing}, unexpected {unexpected}")
        target = self.loss.target_value_network_params.flatten_keys(".")
        for name, value in target.items():
            key = f"target.{name}"
            if key not in tensors:
                raise ValueError(f"checkpoint lacks the target parameter {name!r}")
            value.data.copy_(tensors[key])

    def load_state(self, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
        """Restore what `state_tensors` / `state_meta` returned."""
        self.load_networks(tensors)
        state: dict[int, dict[str, torch.Tensor]] = {}
        for key, value in tensors.items():
            if key.startswith("optim."):
                _, index, field = key.split(".", 2)
                # Adam keeps "step" on the CPU (capturable=False); its moments live with the parameters.
                state.setdefault(int(index), {})[field] = value.clone() if field == "step" else value.to(self.device)
        self.optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
        self.updates = int(meta.get("updates", 0))
        if self.scheduler is not None:  # its chained step goes on from the restored lr at this update
            self.scheduler.last_epoch = self.updates
        if meta.get("hard_counter") is not None and hasattr(self.target_updater, "counter"):
            self.target_updater.counter = int(meta["hard_counter"])
