"""Policies that need no learning: `random`, `shortest` and `greedy` (the learner issue's baselines).

Each is a callable `policy(td) -> td` writing "action" (MultiOneHot) from the "action_mask" in
`td`; the two planners also read the room's state, so `run_episodes` binds them to its env first
(`policy.bind(env)`). Phases and powers come from `best_allocation`: exhaustive search of the
codebook where it is small (M <= 4 and B0 <= 3), else coordinate ascent over sub-surfaces.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase

from risnoma.actors.room.geometry import STAY
from risnoma.actors.room.model import RoomModel, best_single_capacity
from risnoma.actors.room.programme import rate_to_go
from risnoma.policy.actions import allowed, one_hot_from_indices, resolved_moves
from risnoma.policy.config import DEMO_ALLOCATIONS, check_choice
from risnoma.policy.room_config import RoomConfig

if TYPE_CHECKING:  # annotations only (the env module imports torchrl)
    from risnoma.actors.room.env import RoomEnv


def one_hot_action(choice: torch.Tensor, nvec: tuple[int, ...]) -> torch.Tensor:
    """Branch indices (B, D) -> the MultiOneHot action (B, sum(nvec)), range-checked."""
    return one_hot_from_indices(choice, nvec)


def masked_uniform(
    mask: torch.Tensor,
    nvec: tuple[int, ...],
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Branch indices (B, D), uniform over each branch's allowed choices.

    The argmax of uniform noise over the allowed entries (masked ones score -1) is uniform
    among them; one random draw serves every branch.
    """
    noise = torch.rand(mask.shape, generator=generator, device=mask.device).masked_fill_(~allowed(mask, nvec), -1.0)
    return torch.stack([part.argmax(-1) for part in noise.split(list(nvec), -1)], dim=-1)


class RandomPolicy:
    """Uniform over the masked choices of every branch."""

    def __init__(self, config: RoomConfig, seed: int = 0) -> None:
        self.nvec = config.nvec
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        td["action"] = one_hot_action(masked_uniform(td["action_mask"], self.nvec, self.generator), self.nvec)
        return td


def codebook(n_phases: int, m: int) -> torch.Tensor:
    """Every combination of m choices among n_phases, (n_phases^m, m), lexicographic."""
    return torch.tensor(list(itertools.product(range(n_phases), repeat=m)), dtype=torch.long)


class Allocator:
    """Best phases and power levels for robots at given cells (the step's sum-rate)."""

    def __init__(self, model: RoomModel) -> None:
        c = model.config
        self.model = model
        self.exhaustive = c.n_sub <= 4 and c.bits <= 3
        self.phase_book = codebook(c.n_phases, c.n_sub) if self.exhaustive else None
        self.power_book = codebook(c.power_levels, c.robots)
        self.learned_phases = c.ris_enabled and c.phase_mode == "learned"
        # per cell, for `strongest`: the single-robot gain with every path aligned (best_single_capacity's
        # g*), and each sub-surface's codebook phase nearest the one aligning its cascade with the direct path
        self._single_gain = (model.direct.abs() + model.cascade.abs().sum(-1)) ** 2 + model.nlos
        align = model.direct.angle().unsqueeze(1) - model.cascade.angle()  # (n_cells, M)
        self._aligned = torch.remainder(torch.round(align / (2 * torch.pi / c.n_phases)), c.n_phases).long().cpu()

    def _sum(self, cells: torch.Tensor, phases: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
        _, rates, _ = self.model.evaluate(cells, phases, levels, self.model.config.order)
        return rates.sum(-1)

    def best(
        self,
        cells: torch.Tensor,
        rounds: int = 2,
        quick: bool = False,
        powers: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """For C candidate position sets (C, X): phases (C, M), levels (C, X), sum-rate (C,).

        Alternates phases and powers `rounds` times; `quick` uses coordinate ascent over
        sub-surfaces even where the codebook is small, and `powers=False` keeps equal powers
        (both to screen many candidates).
        """
        c = self.model.config
        n = cells.shape[0]
        phases = torch.zeros(n, c.n_sub, dtype=torch.long)
        levels = torch.zeros(n, c.robots, dtype=torch.long)
        for _ in range(rounds):
            if self.learned_phases:
                phases = self._best_phases(cells, phases, levels, quick)
            if c.access == "noma" and powers:
                levels = self._search(cells, phases, levels, self.power_book, which="levels")
        return phases, levels, self._sum(cells, phases, levels)

    def strongest(self, cells: torch.Tensor, quick: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """For C position sets (C, X): the phases (C, M) aligned for the strongest robot alone (the one
        whose cell has the most single-robot capacity, the lowest of tied ones: each sub-surface at the
        codebook entry nearest the phase that aligns its cascade with that robot's direct path), the best
        levels (C, X) for them, and the sum-rate (C,). On the planner's paths it reaches 0.999 of `best`
        (bench/README.md), and it is one consistent choice where `best`'s optimum is flat. Without
        learned phases (no RIS, or fixed ones), and under OMA, whose orthogonal shares make every
        robot's rate count (the rule loses 5-8% there: 189.8 against 199.9 at K = 30 and 203.4
        against 220.6 at K = 50 on the report's 30 sets), `best` (`quick` as there)."""
        c = self.model.config
        if not self.learned_phases or c.access != "noma":
            return self.best(cells, quick=quick)
        first = cells.gather(1, self._single_gain[cells].argmax(1, keepdim=True)).squeeze(1)  # (C,)
        phases = self._aligned[first.cpu()]  # (C, M)
        levels = torch.zeros(cells.shape[0], c.robots, dtype=torch.long)
        levels = self._search(cells, phases, levels, self.power_book, which="levels")
        return phases, levels, self._sum(cells, phases, levels)

    def best_phases(self, cells: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
        """The best phases (C, M) for robots at `cells` (C, X) with the power levels `levels` (C, X)
        held (an exhaustive search where the codebook is small, else coordinate ascent)."""
        start = torch.zeros(cells.shape[0], self.model.config.n_sub, dtype=torch.long)
        return self._best_phases(cells, start, levels) if self.learned_phases else start

    def _best_phases(self, cells, phases, levels, quick: bool = False) -> torch.Tensor:
        if self.phase_book is not None and not quick:  # the exhaustive search
            return self._search(cells, phases, levels, self.phase_book, which="phases")
        c = self.model.config
        single = torch.arange(c.n_phases)
        for m in range(c.n_sub):  # coordinate ascent over sub-surfaces
            book = phases.unsqueeze(1).repeat(1, c.n_phases, 1)
            book[:, :, m] = single
            scores = self._sum(
                cells.repeat_interleave(c.n_phases, 0), book.flatten(0, 1), levels.repeat_interleave(c.n_phases, 0)
            ).view(-1, c.n_phases)
            phases = book[torch.arange(len(cells)), scores.argmax(1)]
        return phases

    def _search(self, cells, phases, levels, book: torch.Tensor, which: str) -> torch.Tensor:
        """Try every row of `book` for `which` in every candidate; return the best per candidate."""
        n, k = cells.shape[0], book.shape[0]
        rep = lambda t: t.repeat_interleave(k, 0)  # noqa: E731
        tiled = book.repeat(n, 1)
        if which == "phases":
            scores = self._sum(rep(cells), tiled, rep(levels))
        else:
            scores = self._sum(rep(cells), rep(phases), tiled)
        return book[scores.view(n, k).argmax(1)]


class _Planner:
    """Shared parts of the two planners: binding to an env and assembling the action."""

    def __init__(self, config: RoomConfig) -> None:
        self.config = config
        self._env: RoomEnv | None = None
        self.allocator: Allocator | None = None

    @property
    def env(self) -> RoomEnv:
        """The env `bind` gave, whose state the planner reads."""
        if self._env is None:
            raise RuntimeError(f"{type(self).__name__} reads the room's state: bind(env) it first")
        return self._env

    def bind(self, env: RoomEnv) -> _Planner:
        self._env = env
        self.allocator = Allocator(env.model)
        return self

    def _action(self, phases, moves, levels) -> torch.Tensor:
        return one_hot_action(torch.cat([phases, moves, levels], dim=1), self.config.nvec)

    def _move_mask(self, td: TensorDictBase) -> torch.Tensor:
        c = self.config
        start = c.n_sub * c.n_phases
        return td["action_mask"][:, start : start + 5 * c.robots].view(-1, c.robots, 5)

    def _targets(self) -> torch.Tensor:
        return self.env.neighbour_cells().clamp(min=0)  # (B, X, 5)


class ShortestPolicy(_Planner):
    """Geodesic shortest paths, waiting in place to avoid conflicts; best phases and powers."""

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        env = self.env
        allowed = self._move_mask(td)
        targets = self._targets()
        dist = env.distance_to_goal(targets).float()
        dist = torch.where(allowed, dist, torch.inf)
        dist[..., STAY] += 0.5  # wait only when no allowed move gets closer
        moves, chosen = resolved_moves(-dist, targets)  # robots in index order, none entering an earlier one's cell
        assert self.allocator is not None
        phases, levels, _ = self.allocator.best(chosen)
        td["action"] = self._action(phases, moves, levels)
        return td


class RateAwarePolicy(_Planner):
    """Paths planned for rate: each robot's by dynamic programming over (cell, time) on its own
    single-robot rate map (`model.best_single_capacity`: all the power, phases aligned for it
    alone) within its horizon less the masks' `reserve_steps`, arriving at its goal on time and
    avoiding obstacles; conflicts resolved as `shortest` does (robots in index order, none enters
    a cell an earlier one enters this step); each step's phases and powers searched as `shortest`
    does. The value table is kept per room and robot (float32, horizon x cells) for its episode;
    with the plan observation the env keeps the same programme's tables, and the planner reads them.

    `quick`: the phases by coordinate ascent over sub-surfaces instead of the exhaustive codebook
    (7.5x the steps per second here, the same sum-rate within 0.2%: what the actors' demonstration
    rooms use, `[actor] demo_envs`). `allocation = "strongest"`: each step's phases aligned for the
    robot entering the most single-robot capacity and the best powers for them (`Allocator.strongest`)
    instead of the search: one consistent answer where the search's optimum is flat (`[actor]
    demo_allocation`).
    """

    def __init__(self, config: RoomConfig, quick: bool = False, allocation: str = "search") -> None:
        super().__init__(config)
        check_choice("allocation", allocation, DEMO_ALLOCATIONS)
        self.quick = quick
        self.allocation = allocation

    def bind(self, env: RoomEnv) -> RateAwarePolicy:
        super().bind(env)
        self._plans: dict[tuple[int, int], torch.Tensor] = {}
        self._planned_for: dict[int, tuple] = {}
        if env.config.observation != "plan":  # else the env keeps the programme's tables (`_scores`)
            self.capacity = torch.as_tensor(best_single_capacity(self.config), dtype=torch.float32)
        return self

    def _values(self, goal: int, steps: int) -> torch.Tensor:
        """V[t, c]: the most rate a robot at c after t steps can still collect and be at `goal`
        after `steps` steps (-inf where it cannot): `rate_to_go` by steps left, turned round."""
        geo = self.env.geometry
        first = torch.full((1, geo.n_cells), -torch.inf)
        first[0, goal] = 0.0
        rows = [first[0]] + [v[0].clone() for v in rate_to_go(self.capacity, geo.nx, geo.ny, first, steps)]
        return torch.stack(rows[::-1])

    def _replan(self) -> None:
        env = self.env
        for b in range(env.batch_size[0]):
            key = (int(env.horizon[b]), tuple(env.start[b].tolist()), tuple(env.goal[b].tolist()))
            if self._planned_for.get(b) == key and int(env.t[b]) > 0:
                continue
            steps = max(int(env.horizon[b]) - self.config.reserve_steps, 1)
            for i in range(self.config.robots):
                self._plans[b, i] = self._values(int(env.goal[b, i]), steps)
            self._planned_for[b] = key

    def _scores(self) -> torch.Tensor:
        """Each robot's 5 moves' capacity plus programme value a step later (B, X, 5); the env's own
        tables of the same programme where it keeps them (the plan observation)."""
        env, c = self.env, self.config
        if env.config.observation == "plan":
            return env.move_scores()
        self._replan()
        targets = self._targets()  # (B, X, 5)
        score = torch.full((targets.shape[0], c.robots, 5), -torch.inf)
        for r in range(targets.shape[0]):
            t = int(env.t[r])
            for i in range(c.robots):
                plan = self._plans[r, i]
                row = plan[min(t + 1, plan.shape[0] - 1)]
                score[r, i] = self.capacity[targets[r, i]] + row[targets[r, i]]
        return score

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        env = self.env
        allowed = self._move_mask(td)
        targets = self._targets()  # (B, X, 5)
        score = torch.where(allowed, self._scores(), torch.tensor(-torch.inf))
        # Off the plan (refused or waited too long): head for the goal as `shortest` does.
        dist = env.distance_to_goal(targets).float()
        fallback = -torch.where(allowed, dist + 0.5 * (torch.arange(5) == STAY), torch.tensor(torch.inf))
        score = torch.where(torch.isinf(score).all(-1, keepdim=True), fallback, score)
        moves, chosen = resolved_moves(score, targets)
        assert self.allocator is not None
        if self.allocation == "strongest":
            phases, levels, _ = self.allocator.strongest(chosen, quick=self.quick)
        else:
            phases, levels, _ = self.allocator.best(chosen, quick=self.quick)
        td["action"] = self._action(phases, moves, levels)
        return td


class GreedyPolicy(_Planner):
    """The allowed joint move, phases and powers that maximise the next step's sum-rate.

    Every allowed joint move of every room (at most 5^X) is screened with quick phases at equal
    powers; the best one per room then gets the full phase and power search.
    """

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        allowed = self._move_mask(td)  # (B, X, 5)
        targets = self._targets()
        b, x = allowed.shape[:2]
        joint = torch.tensor(list(itertools.product(range(5), repeat=x)), dtype=torch.long)  # (J, X)
        robot = torch.arange(x)
        permitted = allowed[:, robot, joint].all(-1)  # (B, J): every robot's move is in its mask
        cells = targets[:, robot, joint]  # (B, J, X)
        distinct = (cells[..., :, None] != cells[..., None, :]).sum((-1, -2)) == x * (x - 1)
        ok = permitted & distinct & ~(joint == STAY).all(1)
        # Nothing but all-stay (or only colliding moves) left: fall back to the permitted moves,
        # all-stay included, so the pick never leaves the masks (every robot has a permitted move).
        stuck = ~ok.any(1)
        ok[stuck] = permitted[stuck] & distinct[stuck]
        stuck = ~ok.any(1)
        ok[stuck] = permitted[stuck]
        assert self.allocator is not None
        flat = cells[ok]
        _, _, score = self.allocator.best(flat, rounds=1, quick=True, powers=False)
        scores = torch.full(ok.shape, -torch.inf, dtype=score.dtype)
        scores[ok] = score
        pick = scores.argmax(1)
        moves = joint[pick]
        phases, levels, _ = self.allocator.best(cells[torch.arange(b), pick])
        td["action"] = self._action(phases, moves, levels)
        return td


def random_policy(config: RoomConfig, seed: int = 0) -> RandomPolicy:
    return RandomPolicy(config, seed)


def shortest_policy(config: RoomConfig) -> ShortestPolicy:
    return ShortestPolicy(config)


def greedy_policy(config: RoomConfig) -> GreedyPolicy:
    return GreedyPolicy(config)


def rate_aware_policy(config: RoomConfig) -> RateAwarePolicy:
    return RateAwarePolicy(config)


POLICIES: dict[str, Callable[[RoomConfig], Callable[[TensorDictBase], TensorDictBase]]] = {
    "random": random_policy,
    "shortest": shortest_policy,
    "greedy": greedy_policy,
    "rate-aware": rate_aware_policy,
}

__all__ = [
    "RandomPolicy",
    "ShortestPolicy",
    "GreedyPolicy",
    "RateAwarePolicy",
    "Allocator",
    "random_policy",
    "shortest_policy",
    "greedy_policy",
    "rate_aware_policy",
    "POLICIES",
    "one_hot_action",
    "masked_uniform",
]
