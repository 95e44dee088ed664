"""Whole episodes on fixed endpoint sets, and the per-episode report of room.md section 8."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from tensordict import TensorDictBase

from risnoma.actors.room.env import RoomEnv
from risnoma.policy.room_config import RoomConfig

Policy = Callable[[TensorDictBase], TensorDictBase]


@dataclass
class EpisodeReport:
    """One episode (room.md section 8). Rates in bit/s/Hz, lengths in metres."""

    endpoints: list[list[float]]  # X rows of (x0, y0, x1, y1)
    sum_rate: float = 0.0  # trajectory sum-rate: sum over steps of sum_i R_i
    episode_return: float = 0.0
    steps: int = 0
    horizon: int = 0
    path_length: list[float] = field(default_factory=list)  # per robot: moves x cell
    qos_violations: int = 0  # robot-steps below R_bar
    refused: int = 0
    arrived: bool = False
    positions: list[list[list[float]]] = field(default_factory=list)  # per step (incl. start): X x (x, y)
    phases: list[list[int]] = field(default_factory=list)  # per step
    powers: list[list[int]] = field(default_factory=list)
    order: list[list[int]] = field(default_factory=list)
    rates: list[list[float]] = field(default_factory=list)

    def summary(self) -> dict:
        """The scalar fields only (for tables and JSON summaries)."""
        d = asdict(self)
        for k in ("positions", "phases", "powers", "order", "rates", "endpoints"):
            d.pop(k)
        return d


def endpoint_sets(config: RoomConfig, n: int, seed: int = 0) -> np.ndarray:
    """n fixed endpoint sets (n, X, 4) in metres, uniform in the bands with the separation rule."""
    return RoomEnv(config, batch_size=[1], seed=seed).draw_endpoint_sets(n)


@torch.no_grad()
def run_episodes(
    config: RoomConfig,
    policy: Policy,
    sets: np.ndarray | torch.Tensor,
    seed: int = 0,
    env: RoomEnv | None = None,
    on_step: Callable[[int, int, int], None] | None = None,
) -> list[EpisodeReport]:
    """Roll out `policy` once on each endpoint set, all sets side by side in one batched env.

    Policies with a `bind(env)` method (the planners) are bound to the env first. `on_step(t,
    horizon, running)` is called after every step (progress for a person waiting).
    """
    sets = np.asarray(sets, dtype=np.float64)
    env = env or RoomEnv(config, batch_size=[len(sets)], seed=seed)
    env.assign_endpoints(sets)
    if hasattr(policy, "bind"):
        policy.bind(env)
    td = env.reset()
    geo = env.geometry
    reports = [EpisodeReport(endpoints=s.tolist(), horizon=int(h)) for s, h in zip(sets, env.horizon, strict=True)]
    for b, r in enumerate(reports):
        r.positions.append(geo.centre(env.pos[b].numpy()).tolist())
    moved = np.zeros((len(sets), config.robots))
    live = torch.ones(len(sets), dtype=torch.bool)
    while live.any():
        td = policy(td)
        before = env.pos.clone()
        out = env.step(td)["next"]
        moved += (env.pos != before).numpy() * live.numpy()[:, None]
        for b in live.nonzero().flatten().tolist():
            r = reports[b]
            r.steps += 1
            r.sum_rate += float(out["sum_rate"][b])
            r.episode_return += float(out["reward"][b])
            r.qos_violations += int(out["qos_violations"][b])
            r.refused += int(out["refused"][b])
            r.positions.append(geo.centre(env.pos[b].numpy()).tolist())
            r.phases.append(env.phases[b].tolist())
            r.powers.append(env.levels[b].tolist())
            r.order.append(env.order[b].tolist())
            r.rates.append(env.rates[b].tolist())
            if bool(out["done"][b]):
                r.arrived = bool(out["terminated"][b])
        live &= ~out["done"].squeeze(1)
        td = out
        if on_step is not None:
            on_step(max(r.steps for r in reports), int(env.horizon.max()), int(live.sum()))
    for b, r in enumerate(reports):
        r.path_length = (moved[b] * config.cell).round(6).tolist()
    return reports


def mean_report(reports: list[EpisodeReport]) -> dict:
    """Averages of the scalar fields over episodes (arrival as a fraction)."""
    rows = [r.summary() for r in reports]
    out: dict = {}
    for k, v in rows[0].items():
        if isinstance(v, list):
            out[k] = np.mean([row[k] for row in rows], axis=0).round(4).tolist()
        else:
            out[k] = float(np.mean([float(row[k]) for row in rows]))
    return out


__all__ = ["EpisodeReport", "endpoint_sets", "run_episodes", "mean_report", "Policy"]
