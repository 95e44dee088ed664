"""`risnoma evaluate --diagnose`: where the learned policy's sum-rate is lost against the rate-aware
planner, on the evaluated endpoint sets.

Four rollouts on the same sets in one batched env, each policy `td -> td` writing "action":
learned (the greedy network), rate-aware (the planner), and two swaps of their parts. A swap
replays the moves of a recorded rollout, so its robots stand on that rollout's cells step by step
(the env's refusals depend on positions and time only), and takes phases and powers from the
other side. Replaying the rate-aware moves gives what calling the planner would: its moves read
positions and time, never phases.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.table import Table
from tensordict import TensorDictBase

from risnoma.actors.room import RoomEnv
from risnoma.actors.room.policies import Allocator, RateAwarePolicy, one_hot_action
from risnoma.learner.loss import Learner
from risnoma.policy.actions import indices_from_one_hot
from risnoma.policy.room_config import RoomConfig

Allocate = Callable[[TensorDictBase, int], tuple[torch.Tensor, torch.Tensor]]


@dataclass
class _Rollout:
    """Every room's episode, padded to the longest: per step [T, B, ...] (cells [T + 1, B, X])."""

    actions: torch.Tensor  # branch indices (T, B, D)
    cells: torch.Tensor  # the robots' cells, the start included
    reward: torch.Tensor
    sum_rate: torch.Tensor
    qos: torch.Tensor
    refused: torch.Tensor
    q: torch.Tensor  # the chosen joint Q (NaN where the policy writes no "action_value")
    live: torch.Tensor  # bool: the step belongs to the room's episode

    def per_episode(self, name: str) -> np.ndarray:
        """Sum over each room's own steps of the per-step field `name`, (B,)."""
        return (getattr(self, name).double() * self.live).sum(0).numpy()


@torch.no_grad()
def _rollout(env: RoomEnv, policy: Callable[[TensorDictBase], TensorDictBase], seed: int) -> _Rollout:
    """Roll `policy` out in every room of `env` (its endpoints assigned) until each is done."""
    env.set_seed(seed)  # the same draws (sampled fading, random orders) for every rollout
    td = env.reset()
    steps: dict[str, list[torch.Tensor]] = {
        k: [] for k in ("actions", "reward", "sum_rate", "qos", "refused", "q", "live")
    }
    cells = [env.pos.clone()]
    live = torch.ones(env.batch_size[0], dtype=torch.bool)
    while live.any():
        td = policy(td)
        action = td["action"]
        values = td.get("action_value", None)
        q = (values * action).sum(-1) if values is not None else torch.full(live.shape, torch.nan)
        out = env.step(td)["next"]
        per_step = {
            "actions": indices_from_one_hot(action, env.config.nvec),
            "q": q,
            "live": live.clone(),
            "reward": out["reward"],
            "sum_rate": out["sum_rate"],
            "qos": out["qos_violations"],
            "refused": out["refused"],
        }
        for key, value in per_step.items():  # (B, 1) info -> (B,)
            steps[key].append(value if key == "actions" else value.reshape(-1))
        cells.append(env.pos.clone())
        live &= ~out["done"].squeeze(1)
        td = out
    return _Rollout(cells=torch.stack(cells), **{k: torch.stack(v) for k, v in steps.items()})


class _Replay:
    """Moves replayed from a recorded rollout's `moves` (T, B, X); phases and powers (each (B, .))
    from `allocate(td, step)`."""

    def __init__(self, nvec: tuple[int, ...], moves: torch.Tensor, allocate: Allocate) -> None:
        self.nvec, self.moves, self.allocate, self.step = nvec, moves, allocate, 0

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        phases, levels = self.allocate(td, self.step)
        td["action"] = one_hot_action(torch.cat([phases, self.moves[self.step], levels], 1), self.nvec)
        self.step += 1
        return td


def _branches(room: RoomConfig) -> tuple[slice, slice, slice]:
    """Phase, move and power branches of an action's indices (room.md section 7)."""
    m, x = room.n_sub, room.robots
    return slice(0, m), slice(m, m + x), slice(m + x, m + 2 * x)


def _best_allocations(env: RoomEnv, learned: _Rollout, chunk: int = 64) -> tuple[Allocate, Allocate, float]:
    """At the cells the learned rollout stands on after each step (refused moves included):
    (1) the best allocation: the allocator's phases and powers, its phases for the learned powers,
    or the learned ones, whichever scores most (the allocator alternates phase and power searches,
    no joint optimum; so the gap is >= 0 per step, and >= the phases' alone);
    (2) the best phases: the allocator's phases for the learned powers, or the learned ones;
    and the share of (step, sub-surface) where the learned phase is the allocator's (1).
    The cells are known before the replay, so every step is searched up front, `chunk` at a time."""
    allocator, room = Allocator(env.model), env.config
    phase, _, power = _branches(room)
    phases, levels = learned.actions[..., phase], learned.actions[..., power]  # (T, B, .)
    live = learned.live
    cells, mine, held = learned.cells[1:][live], phases[live], levels[live]  # (N, .)
    both = [allocator.best(part) for part in cells.split(chunk)]
    best_phases, best_levels, best_score = (torch.cat(parts) for parts in zip(*both, strict=True))
    found = torch.cat([allocator.best_phases(c, h) for c, h in zip(cells.split(chunk), held.split(chunk), strict=True)])
    rate = lambda p, lv: env.model.evaluate(cells, p, lv, room.order)[1].sum(-1)  # noqa: E731
    score_mine, score_found = rate(mine, held), rate(found, held)
    phase_only = torch.where((score_found >= score_mine)[:, None], found, mine)
    use_both = (best_score >= torch.maximum(score_mine, score_found))[:, None]
    alloc_phases, alloc_levels = phases.clone(), levels.clone()
    alloc_phases[live] = torch.where(use_both, best_phases, phase_only)
    alloc_levels[live] = torch.where(use_both, best_levels, held)
    only_phases = phases.clone()
    only_phases[live] = phase_only
    agreement = float((mine == best_phases).double().mean()) if mine.numel() else 1.0
    return (
        lambda td, step: (alloc_phases[step], alloc_levels[step]),
        lambda td, step: (only_phases[step], levels[step]),
        agreement,
    )


def _learned_allocation(learner: Learner, room: RoomConfig) -> Allocate:
    """The network's greedy phases and powers from the current observation."""
    phase, _, power = _branches(room)

    def allocate(td: TensorDictBase, step: int) -> tuple[torch.Tensor, torch.Tensor]:
        choice = indices_from_one_hot(learner.act(td)["action"], room.nvec)
        return choice[:, phase], choice[:, power]

    return allocate


def discounted_returns(rewards: Sequence[float] | np.ndarray, gamma: float) -> np.ndarray:
    """G_t = sum_k gamma^k r_{t+k}, from every step t to the end of `rewards` (one episode)."""
    out = np.zeros(len(rewards))
    acc = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        acc = float(rewards[t]) + gamma * acc
        out[t] = acc
    return out


def q_vs_return(q: Sequence[np.ndarray], returns: Sequence[np.ndarray], width: int = 10) -> list[dict[str, Any]]:
    """Mean Q, mean G and mean Q - G over every episode's steps in bins of `width` steps
    (0 .. width - 1, ...); `q[e]`, `returns[e]`: episode e's per-step values."""
    longest = max(len(g) for g in returns)
    bins = []
    for lo in range(0, longest, width):
        qs = np.concatenate([v[lo : lo + width] for v in q])
        gs = np.concatenate([g[lo : lo + width] for g in returns])
        if len(gs):
            bins.append(
                {
                    "steps": f"{lo}-{min(lo + width, longest) - 1}",
                    "count": len(gs),
                    "q": float(qs.mean()),
                    "return": float(gs.mean()),
                    "error": float((qs - gs).mean()),
                }
            )
    return bins


def diagnose(
    room: RoomConfig, learner: Learner, sets: np.ndarray, seed: int = 0, env: RoomEnv | None = None, bin_width: int = 10
) -> dict[str, Any]:
    """Say where the learned policy's rate is lost against the rate-aware planner on `sets`.

    Sum-rates are trajectory sum-rates (bit/s/Hz), means over the sets:
    - "learned": the greedy network's rollouts; "rate_aware": the planner's.
    - "learned_moves_best_allocation": the learned rollout's moves replayed (the same cells step by
      step) with the planners' allocator's phases and powers at the cells the robots then stand on
      (or the learned ones where those score more, so no step loses rate).
    - "planner_moves_learned_allocation": the rate-aware moves replayed, the network's greedy
      phases and powers from each step's observation: the swap in the other order.
    - "allocation_gap" = learned moves + best allocation - learned: rate lost to phases and powers;
      "path_gap" = rate-aware - learned moves + best allocation: rate lost to where the robots go;
      "gap" = their sum, rate-aware - learned.
    - "learned_moves_best_phases": the learned moves and powers, the allocator's phases for those
      powers (or the learned ones where those score more); "phase_gap" = that - learned: the part of
      the allocation gap the phases lose, "power_gap" = the rest; "phase_agreement": the share of
      (step, sub-surface) whose learned phase is the best allocation's (1 / 2^bits by chance).
    - "qos", "refused": per-episode means of QoS violations (robot-steps below R_bar) and refused
      moves (an all-stay step counts one), learned and rate-aware; "*_step_share": the share of
      steps in which some move was refused.
    - "q_vs_return": for the learned rollouts, bins of `bin_width` steps of the episode, each with
      the mean chosen joint Q (the sum over branches of the greedy network's chosen values), the
      mean discounted return G_t = sum_k gamma^k r_{t+k} received from t to the episode's end
      (gamma the learner's), their mean difference and the number of steps. A truncated episode's
      G stops at the horizon while Q counts on past it, so late bins read high there.
    - "episodes": each rollout's per-set sum-rates.

    Args:
        room: the room the learner acts in.
        learner: the trained learner (its greedy network acts).
        sets: endpoint sets (S, X, 4) in metres.
        seed: seeds the env's draws (the same for every rollout).
        env: a `RoomEnv` of batch S to reuse (building one computes the room's distance maps).
        bin_width: steps per bin of "q_vs_return".
    """
    if learner.nvec != tuple(room.nvec) or learner.obs_dim != room.obs_dim:
        raise ValueError(f"the checkpoint's network (nvec {learner.nvec}) does not fit the room (nvec {room.nvec})")
    sets = np.asarray(sets, dtype=np.float64)
    env = env if env is not None else RoomEnv(room, batch_size=[len(sets)], seed=seed)
    env.assign_endpoints(sets)
    _, move, _ = _branches(room)
    learned = _rollout(env, learner.act, seed)
    rate_aware = _rollout(env, RateAwarePolicy(room).bind(env), seed)
    best_allocation, best_phases, agreement = _best_allocations(env, learned)
    best_alloc = _rollout(env, _Replay(room.nvec, learned.actions[..., move], best_allocation), seed)
    best_phase = _rollout(env, _Replay(room.nvec, learned.actions[..., move], best_phases), seed)
    learned_alloc = _rollout(
        env, _Replay(room.nvec, rate_aware.actions[..., move], _learned_allocation(learner, room)), seed
    )
    rollouts = {
        "learned": learned,
        "learned_moves_best_allocation": best_alloc,
        "planner_moves_learned_allocation": learned_alloc,
        "rate_aware": rate_aware,
    }
    episodes = {name: r.per_episode("sum_rate").tolist() for name, r in rollouts.items()}
    doc: dict[str, Any] = {name: float(np.mean(v)) for name, v in episodes.items()}
    doc["learned_moves_best_phases"] = float(best_phase.per_episode("sum_rate").mean())
    doc["allocation_gap"] = doc["learned_moves_best_allocation"] - doc["learned"]
    doc["phase_gap"] = doc["learned_moves_best_phases"] - doc["learned"]
    doc["power_gap"] = doc["allocation_gap"] - doc["phase_gap"]
    doc["phase_agreement"] = agreement
    doc["path_gap"] = doc["rate_aware"] - doc["learned_moves_best_allocation"]
    doc["gap"] = doc["rate_aware"] - doc["learned"]
    pair = {"learned": learned, "rate_aware": rate_aware}
    doc["qos"] = {name: float(r.per_episode("qos").mean()) for name, r in pair.items()}
    doc["refused"] = {name: float(r.per_episode("refused").mean()) for name, r in pair.items()}
    for name, r in pair.items():
        doc["refused"][f"{name}_step_share"] = float(((r.refused > 0) & r.live).sum() / r.live.sum())
    gamma = float(learner.cfg.gamma)
    lengths = learned.live.sum(0).tolist()
    q = [learned.q[:n, b].double().numpy() for b, n in enumerate(lengths)]
    g = [discounted_returns(learned.reward[:n, b].double().numpy(), gamma) for b, n in enumerate(lengths)]
    doc["q_vs_return"] = q_vs_return(q, g, bin_width)
    doc["gamma"] = gamma
    doc["episodes"] = episodes
    return doc


def print_diagnosis(doc: dict[str, Any], console: Console | None = None) -> None:
    """The diagnosis as three narrow tables (they fit 80 columns, the width off a terminal)."""
    console = console or Console()
    rates = Table(
        title="where the rate is lost (mean trajectory sum-rate, bit/s/Hz)",
        caption=f"allocation gap {doc['allocation_gap']:+.1f} (phases {doc['phase_gap']:+.1f}, powers "
        f"{doc['power_gap']:+.1f}), path gap {doc['path_gap']:+.1f}, rate-aware - learned {doc['gap']:+.1f}; "
        f"learned phases the best's: {100 * doc['phase_agreement']:.0f}%",
    )
    for header in ("rollout", "sum-rate", "vs learned"):
        rates.add_column(header, justify="left" if header == "rollout" else "right", no_wrap=True)
    labels = {
        "learned": "learned",
        "learned_moves_best_phases": "learned moves and powers + best phases",
        "learned_moves_best_allocation": "learned moves + best allocation",
        "planner_moves_learned_allocation": "planner moves + learned allocation",
        "rate_aware": "rate-aware",
    }
    for key, label in labels.items():
        rates.add_row(label, f"{doc[key]:.1f}", f"{doc[key] - doc['learned']:+.1f}")
    console.print(rates)
    faults = Table(title="per episode", caption="QoS: robot-steps below R_bar")
    for header in ("", "QoS", "refused", "steps with a refusal"):
        faults.add_column(header, justify="right", no_wrap=True)
    for key in ("learned", "rate_aware"):
        faults.add_row(
            labels[key],
            f"{doc['qos'][key]:.1f}",
            f"{doc['refused'][key]:.1f}",
            f"{100 * doc['refused'][f'{key}_step_share']:.1f}%",
        )
    console.print(faults)
    values = Table(title=f"learned: Q against return G (gamma {doc['gamma']:g})")
    for header in ("steps", "n", "Q", "G", "Q - G"):
        values.add_column(header, justify="right", no_wrap=True)
    for row in doc["q_vs_return"]:
        values.add_row(
            row["steps"], str(row["count"]), f"{row['q']:.2f}", f"{row['return']:.2f}", f"{row['error']:+.2f}"
        )
    console.print(values)


__all__ = ["diagnose", "discounted_returns", "q_vs_return", "print_diagnosis"]
