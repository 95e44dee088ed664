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
"""
from __future__ import annotations

import logging
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import MultiOneHot
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate, ValueEstimators

from risnoma.bus.transition import PRIORITY_KEY
from risnoma.policy.config import LearnerConfig
from risnoma.policy.network import BranchingQNet, make_q_policy

log = logging.getLogger("risnoma.learner")


class Learner:
    """Online network, target network, loss, optimiser and counters of one D3QN learner.

    Args:
        cfg: the learner's configuration (algo switches, sizes, rates).
        obs_dim: observation length.
        nvec: action branch sizes in branch order.
        seed: seeds the network's initial weights.
    """

    def __init__(self, cfg: LearnerConfig, obs_dim: int, nvec: tuple[int, ...], seed: int = 0,
                 device: torch.device | str = "cpu") -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        self.obs_dim, self.nvec = int(obs_dim), tuple(int(n) for n in nvec)
        self.spec = MultiOneHot(self.nvec, device=self.device)
        with torch.random.fork_rng():  # built on the CPU, so a seed gives the same weights on every device
            torch.manual_seed(seed)
            self.net = BranchingQNet(self.obs_dim, self.nvec, cfg.hidden, dueling=cfg.dueling).to(self.device)
        self.policy = make_q_policy(self.net, self.spec)
        self.loss = DQNLoss(
            self.policy,
            delay_value=True,
            double_dqn=cfg.double,
            action_space=self.spec,
            loss_function=cfg.loss_function,
        )
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr)
        self.target_updater: SoftUpdate | HardUpdate
        if cfg.target_update == "soft":
            self.target_updater = SoftUpdate(self.loss, tau=cfg.tau)
        else:
            self.target_updater = HardUpdate(self.loss, value_network_update_interval=max(0, cfg.hard_interval - 1))
        self._params = [p for p in self.loss.parameters() if p.requires_grad]
        self.updates = 0

    def _here(self, td: TensorDictBase) -> TensorDictBase:
        """`td` on the learner's device (pinned CPU memory moves without blocking)."""
        return td if td.device == self.device else td.to(self.device, non_blocking=True)

    @torch.no_grad()
    def act(self, td: TensorDictBase) -> TensorDictBase:
        """Greedy masked action for the states in `td` (writes "action", on `td`'s device)."""
        if self.device.type == "cpu":
            return self.policy(td)
        td.set("action", self.policy(self._here(td))["action"].to(td.device))
        return td

    @torch.no_grad()
    def priorities(self, batch: TensorDictBase) -> torch.Tensor:
        """|TD error| [B] of `batch` under the current networks, without a gradient step (what an
        actor sends as the initial priority of its transitions)."""
        work = self._here(batch)
        self.loss(work)
        return work["td_error"].clamp_min(0).sqrt().reshape(batch.shape).to(batch.device)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One gradient step on `batch`; writes "td_error" and "priority" into it.

        Returns:
            metrics: loss, mean chosen Q, mean |TD error|, gradient norm (before clipping).
        """
        work = self._here(batch)  # a CUDA learner: the batch moves once, the update stays on the GPU
        loss_td = self.loss(work)
        loss = loss_td["loss"]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.grad_clip > 0:
            grad_norm = torch.nn.utils.clip_grad_norm_(self._params, self.cfg.grad_clip)
        else:
            grad_norm = torch.zeros(())
        self.optimizer.step()
        self.target_updater.step()
        self.updates += 1
        td_abs = work["td_error"].detach().clamp_min(0).sqrt()
        if work is not batch:
            batch.set("td_error", work["td_error"].detach().to(batch.device))
        batch.set(PRIORITY_KEY, td_abs.reshape(batch.shape).to(batch.device))
        return {"loss": float(loss.detach()), "td_abs": float(td_abs.mean()), "grad_norm": float(grad_norm)}

    # --- state for checkpoints (tensors only; see learner.checkpoint) ---

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Online and target parameters and the flattened Adam state, as named tensors."""
        out: dict[str, torch.Tensor] = {}
        for name, value in self.net.state_dict().items():
            out[f"online.{name}"] = value
        for name, value in self.loss.target_value_network_params.flatten_keys(".").items():
            out[f"target.{name}"] = value.data
        for i, state in self.optimizer.state_dict()["state"].items():
            for key, value in state.items():
                out[f"optim.{i}.{key}"] = torch.as_tensor(value)
        return out

    def state_meta(self) -> dict[str, Any]:
        """Counters and optimiser hyper-parameters (JSON-able)."""
        groups = self.optimizer.state_dict()["param_groups"]
        counter = getattr(self.target_updater, "counter", None)
        return {"updates": self.updates, "param_groups": groups, "hard_counter": counter}

    def load_state(self, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
        """Restore what `state_tensors` / `state_meta` returned."""
        online = {k[len("online."):]: v for k, v in tensors.items() if k.startswith("online.")}
        missing, unexpected = self.net.load_state_dict(online, strict=False)
        if missing or unexpected:
            raise ValueError(f"checkpoint does not fit this network: missing {missing}, unexpected {unexpected}")
        target = self.loss.target_value_network_params.flatten_keys(".")
        for name, value in target.items():
            key = f"target.{name}"
            if key not in tensors:
                raise ValueError(f"checkpoint lacks the target parameter {name!r}")
            value.data.copy_(tensors[key])
        state: dict[int, dict[str, torch.Tensor]] = {}
        for key, value in tensors.items():
            if key.startswith("optim."):
                _, index, field = key.split(".", 2)
                # Adam keeps "step" on the CPU (capturable=False); its moments live with the parameters.
                state.setdefault(int(index), {})[field] = value.clone() if field == "step" else value.to(self.device)
        self.optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
        self.updates = int(meta.get("updates", 0))
        if meta.get("hard_counter") is not None and hasattr(self.target_updater, "counter"):
            self.target_updater.counter = int(meta["hard_counter"])
