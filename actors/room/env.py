"""`RoomEnv`: B independent RIS-NOMA rooms as one batched torchrl environment (room.md 6-7).

Every room's state lives in (B, ...) tensors and a step is a fixed sequence of vectorised torch
operations; there is no Python loop over rooms or robots. Finished rooms are reset individually
through torchrl's partial reset (`"_reset"`).
"""

from __future__ import annotations

from typing import TypedDict

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Categorical, Composite, MultiOneHot, Unbounded
from torchrl.envs import EnvBase

from risnoma.actors.room.geometry import MOVES, STAY
from risnoma.actors.room.model import RoomModel
from risnoma.actors.room.programme import rate_to_go
from risnoma.policy.actions import branch_names, indices_from_one_hot
from risnoma.policy.room_config import RoomConfig


class _OnDevice(TypedDict):
    """`**d` of every tensor the env makes: its device."""

    device: torch.device


class RoomEnv(EnvBase):
    """B rooms of `config`, stepped together.

    Observation "observation" (B, `config.obs_dim`: 6X + M + 1 for the paper's), per-branch mask "action_mask" (B, sum(nvec)),
    action "action" MultiOneHot(nvec), and per-step info "sum_rate", "refused", "qos_violations".
    Endpoints are `config.endpoints` when given, else one of the candidate sets passed to
    `set_endpoints`, else drawn uniformly in the bands with the separation rule.
    """

    batch_locked = True

    def __init__(
        self,
        config: RoomConfig,
        batch_size: tuple[int, ...] | list[int] | torch.Size = (1,),
        seed: int = 0,
        model: RoomModel | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        device = torch.device(device)
        super().__init__(batch_size=torch.Size(batch_size), device=device)
        if len(self.batch_size) != 1:
            raise ValueError(f"RoomEnv takes a 1-d batch_size [B], got {list(self.batch_size)}")
        self.config = config
        self.model = model or RoomModel(config, device=device)
        if self.model.device != device:
            raise ValueError(f"the room model is on {self.model.device}, the env on {device}")
        d: _OnDevice = {"device": device}  # every tensor of the state and the tables lives on the env's device
        self._d = d
        geo = self.model.geometry
        self.geometry = geo
        b, x, m = self.batch_size[0], config.robots, config.n_sub
        self._neighbours = torch.as_tensor(geo.neighbours, **d)
        self._free = torch.as_tensor(geo.free.reshape(-1), **d)
        self._centres = torch.as_tensor(geo.xy.reshape(-1, 2), dtype=torch.float32, **d)
        self._scale = torch.tensor([config.room_x, config.room_y], dtype=torch.float32, **d)
        self._start_cells = torch.as_tensor(geo.start_cells, **d)
        self._goal_cells = torch.as_tensor(geo.goal_cells, **d)
        # Distance maps from every goal-band cell; a room's robots index them by goal-cell slot.
        self._dist = torch.as_tensor(geo.all_geodesics().astype(np.int32), **d)
        self._branch_names = branch_names(config.n_sub, config.robots)
        self._dist_flat = self._dist.reshape(-1)
        self._others = ~torch.eye(config.robots, dtype=torch.bool, **d)
        self._upper = torch.ones(config.robots, config.robots, dtype=torch.bool, **d).triu(1)
        self._robot_index = torch.arange(config.robots, **d)
        self._slot_of = torch.full((geo.n_cells,), -1, dtype=torch.long, **d)
        self._slot_of[self._goal_cells] = torch.arange(len(self._goal_cells), **d)
        self._candidates: torch.Tensor | None = None  # (S, X, 2) start/goal cells
        self._assigned: torch.Tensor | None = None  # (B, X, 2): room b always gets set b
        self.uniform_share = 0.0  # with candidate sets: the share of resets that draw uniform endpoints
        if config.endpoints is not None:
            self.set_endpoints(torch.tensor([config.endpoints]))
        self._rng = torch.Generator(device=device).manual_seed(seed)
        # State.
        self.pos = torch.zeros(b, x, dtype=torch.long, **d)
        self.start = torch.zeros(b, x, dtype=torch.long, **d)
        self.goal = torch.zeros(b, x, dtype=torch.long, **d)
        self.goal_slot = torch.zeros(b, x, dtype=torch.long, **d)
        self.t = torch.zeros(b, dtype=torch.long, **d)
        self.horizon = torch.ones(b, dtype=torch.long, **d)
        self.phases = torch.zeros(b, m, dtype=torch.long, **d)
        self.levels = torch.zeros(b, x, dtype=torch.long, **d)
        self.rates = torch.zeros(b, x, dtype=self.model.dtype, **d)
        self.order = torch.zeros(b, x, dtype=torch.long, **d)
        n_phase = config.n_sub * config.n_phases
        self._move_slice = slice(n_phase, n_phase + 5 * x)
        self._cell_features: torch.Tensor | None = None
        if config.observation in ("channel", "plan"):
            from risnoma.actors.room.model import best_single_capacity

            capacity = torch.as_tensor(best_single_capacity(config))  # float64, -inf in obstacles
            self._cell_features = self._channel_features(capacity)
        if config.observation == "plan":
            self._capacity = capacity.to(torch.float32).to(d["device"])
            # V[b, i, s, c]: the most rate robot i of room b can collect in s steps from cell c and be at its
            # goal (-inf until the room's first reset)
            self._togo = torch.full((b, x, 1, geo.n_cells), -torch.inf, **d)
        self._make_specs()

    # ---- specs ------------------------------------------------------------------------
    def _make_specs(self) -> None:
        b = self.batch_size
        c = self.config
        n_mask = sum(c.nvec)
        self.observation_spec = Composite(
            observation=Unbounded(b + (c.obs_dim,), dtype=torch.float32),
            action_mask=Binary(n=n_mask, shape=b + (n_mask,), dtype=torch.bool),
            sum_rate=Unbounded(b + (1,), dtype=torch.float32),
            refused=Unbounded(b + (1,), dtype=torch.int64),
            qos_violations=Unbounded(b + (1,), dtype=torch.int64),
            shape=b,
            device=self.device,
        )
        self.action_spec = MultiOneHot(nvec=list(c.nvec), shape=b + (n_mask,), dtype=torch.int64, device=self.device)
        self.reward_spec = Unbounded(b + (1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, b + (1,), dtype=torch.bool),
            terminated=Categorical(2, b + (1,), dtype=torch.bool),
            truncated=Categorical(2, b + (1,), dtype=torch.bool),
            shape=b,
            device=self.device,
        )

    # ---- endpoints --------------------------------------------------------------------
    def set_endpoints(self, sets: torch.Tensor | np.ndarray | list) -> None:
        """Candidate endpoint sets (S, X, 4) in metres (x0, y0, x1, y1), snapped to cells.

        Every set must obey the rules endpoints are drawn by (room.md section 6): each start on a
        free cell of the start band, each goal on a free cell of the goal band, and the robots
        at least `min_separation` cells apart (Chebyshev) at both ends.

        Raises:
            ValueError: naming the set, the robot(s) and the broken rule; no set is taken then.
        """
        arr = np.asarray(sets, dtype=np.float64)
        x = self.config.robots
        if arr.ndim != 3 or arr.shape[1:] != (x, 4):
            raise ValueError(f"endpoint sets must have shape (S, {x}, 4), got {arr.shape}")
        if len(arr) == 0:
            raise ValueError("no endpoint sets given")
        geo, c = self.geometry, self.config
        in_start = np.zeros(geo.n_cells, dtype=bool)
        in_start[geo.start_cells] = True
        ends = (("start", 0, in_start, c.start_band), ("goal", 1, (self._slot_of >= 0).cpu().numpy(), c.goal_band))
        cells = np.zeros((len(arr), x, 2), dtype=np.int64)
        for s, rows in enumerate(arr):
            for i, row in enumerate(rows):
                for end, col, allowed, band in ends:
                    px, py = row[2 * col : 2 * col + 2]
                    where = f"endpoint set {s}, robot {i}: {end}"
                    try:
                        cells[s, i, col] = geo.cell_of(px, py)
                    except ValueError as exc:  # "position (x, y) is outside the room / inside an obstacle"
                        raise ValueError(f"{where} {exc}") from None
                    if not allowed[cells[s, i, col]]:
                        cx, cy = geo.centre(cells[s, i, col])
                        raise ValueError(
                            f"{where} ({px}, {py}) is not in the {end} band {band} (cell centre ({cx:.2f}, {cy:.2f}))"
                        )
        flat = torch.as_tensor(cells, **self._d)
        # The separation rule of the draw (`_chebyshev`); the first offending set is reported.
        close = torch.stack([self._chebyshev(flat[..., 0]), self._chebyshev(flat[..., 1])], 1)  # (S, 2, X, X)
        bad = (close < c.min_separation).nonzero()
        if len(bad):
            s, col, i, j = bad[0].tolist()
            raise ValueError(
                f"endpoint set {s}: the {('starts', 'goals')[col]} of robots {i} and {j} are "
                f"{int(close[s, col, i, j])} cell(s) apart (Chebyshev), need >= "
                f"{c.min_separation}"
            )
        self._candidates = flat

    def assign_endpoints(self, sets: torch.Tensor | np.ndarray | list) -> None:
        """Give room b the endpoint set b (B sets, (B, X, 4) metres) at every reset (evaluation)."""
        if len(sets) != self.batch_size[0]:
            raise ValueError(f"assign_endpoints needs {self.batch_size[0]} sets, got {len(sets)}")
        self.set_endpoints(sets)
        self._assigned, self._candidates = self._candidates, None

    def _draw_endpoints(self, which: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Start and goal cells (n, X) for the rooms selected by the bool mask `which`."""
        n = int(which.sum())
        if self._assigned is not None:
            chosen = self._assigned[which]
            return chosen[..., 0], chosen[..., 1]
        if self._candidates is not None:
            pick = torch.randint(len(self._candidates), (n,), generator=self._rng, **self._d)
            chosen = self._candidates[pick]
            starts, goals = chosen[..., 0], chosen[..., 1]
            if self.uniform_share > 0:  # a mix: some rooms draw uniform endpoints all the same
                mix = torch.rand(n, generator=self._rng, **self._d) < self.uniform_share
                if mix.any():
                    starts[mix], goals[mix] = self._draw_uniform(int(mix.sum()))
            return starts, goals
        return self._draw_uniform(n)

    def _draw_uniform(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Start and goal cells (n, X) drawn uniformly in the bands, with the separation rule."""
        x = self.config.robots
        starts = torch.zeros(n, x, dtype=torch.long, **self._d)
        goals = torch.zeros(n, x, dtype=torch.long, **self._d)
        todo = torch.ones(n, dtype=torch.bool, **self._d)
        while todo.any():  # rejection sampling; a few rounds at most for the default bands
            k = int(todo.sum())
            s = self._start_cells[torch.randint(len(self._start_cells), (k, x), generator=self._rng, **self._d)]
            g = self._goal_cells[torch.randint(len(self._goal_cells), (k, x), generator=self._rng, **self._d)]
            ok = self._separated(s) & self._separated(g)
            idx = todo.nonzero().squeeze(1)[ok]
            starts[idx], goals[idx] = s[ok], g[ok]
            todo[idx] = False
        return starts, goals

    def _chebyshev(self, cells: torch.Tensor) -> torch.Tensor:
        """Chebyshev distances (n, X, X), in cells, between the robots of each row of flat `cells`
        (n, X), entry [., i, j] for i < j; the diagonal and i > j hold 10^6 (each pair once)."""
        ny = self.geometry.ny
        ix, iy = cells // ny, cells % ny
        cheb = torch.maximum((ix[:, :, None] - ix[:, None, :]).abs(), (iy[:, :, None] - iy[:, None, :]).abs())
        return torch.where(self._upper, cheb, 10**6)

    def _separated(self, cells: torch.Tensor) -> torch.Tensor:
        """Every pair at least min_separation cells apart (Chebyshev): (n,) bool."""
        return (self._chebyshev(cells) >= self.config.min_separation).flatten(1).all(1)

    # ---- torchrl hooks ----------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._rng = torch.Generator(device=self.device).manual_seed(int(seed) if seed is not None else 0)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        b = self.batch_size[0]
        if tensordict is not None and "_reset" in tensordict.keys():
            which = tensordict["_reset"].reshape(b)
        else:
            which = torch.ones(b, dtype=torch.bool, **self._d)
        n = int(which.sum())
        if n:
            starts, goals = self._draw_endpoints(which)
            slots = self._slot_of[goals]
            self.pos[which], self.start[which], self.goal[which] = starts, starts, goals
            self.goal_slot[which] = slots
            self.t[which] = 0
            dist0 = self._dist[slots, starts].max(1).values.long()
            self.horizon[which] = dist0 + torch.ceil(dist0.double() * self.config.horizon_slack).long()
            self.phases[which] = 0
            self.levels[which] = 0
            _, rates, order = self.model.evaluate(
                self.pos[which], self.phases[which], self.levels[which], self.config.order, self._rng
            )
            self.rates[which], self.order[which] = rates, order
            if self.config.observation == "plan":
                self._plan_tables(which)
        if n == b:
            obs, mask = self._observation(), self._mask()
        else:  # partial reset: torchrl keeps the other rooms' entries from its input, so only
            # the rooms being reset are computed (the rest are placeholders it discards)
            obs = torch.zeros(b, self.config.obs_dim, **self._d)
            mask = torch.ones(b, sum(self.config.nvec), dtype=torch.bool, **self._d)
            if n:
                obs[which], mask[which] = self._observation(which), self._mask(which)
        zeros = torch.zeros(b, 1, dtype=torch.long, **self._d)
        false = torch.zeros(b, 1, dtype=torch.bool, **self._d)
        return TensorDict(
            observation=obs,
            action_mask=mask,
            sum_rate=self.rates.sum(1, keepdim=True).float(),
            refused=zeros,
            qos_violations=zeros.clone(),
            done=false,
            terminated=false.clone(),
            truncated=false.clone(),
            batch_size=self.batch_size,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        c = self.config
        m, x = c.n_sub, c.robots
        action = tensordict["action"]
        # Exactly one choice per branch, or an ActionError naming the branch (never a gather's IndexError).
        choice = indices_from_one_hot(action, c.nvec, self._branch_names)
        phases, moves, levels = choice[:, :m], choice[:, m : m + x], choice[:, m + x :]
        if c.phase_mode == "random":
            phases = torch.randint(c.n_phases, phases.shape, generator=self._rng, **self._d)
        elif c.phase_mode == "fixed":
            phases = torch.zeros_like(phases)
        target, refused = self._resolve_moves(moves)
        all_stay = (moves == STAY).all(1)
        self.pos = torch.where(refused, self.pos, target)
        self.phases, self.levels = phases, levels
        _, rates, order = self.model.evaluate(self.pos, phases, levels, c.order, self._rng)
        previous = self.rates.sum(1)
        self.rates, self.order = rates, order.contiguous()  # OMA and fixed orders come expanded
        self.t = self.t + 1
        sum_rate = rates.sum(1)
        shortfall = (c.qos - rates).clamp(min=0)
        n_refused = refused.sum(1) + all_stay.long()
        gain = sum_rate if c.reward == "sum_rate" else sum_rate - previous  # eq. (17) for "paper"
        reward = gain - c.qos_penalty * shortfall.sum(1) - c.refused_penalty * n_refused
        terminated = (self.pos == self.goal).all(1)
        truncated = (self.t >= self.horizon) & ~terminated
        return TensorDict(
            observation=self._observation(),
            action_mask=self._mask(),
            sum_rate=sum_rate.float().unsqueeze(1),
            refused=n_refused.unsqueeze(1),
            qos_violations=(rates < c.qos).sum(1, keepdim=True),
            reward=reward.float().unsqueeze(1),
            done=(terminated | truncated).unsqueeze(1),
            terminated=terminated.unsqueeze(1),
            truncated=truncated.unsqueeze(1),
            batch_size=self.batch_size,
        )

    # ---- rules ------------------------------------------------------------------------
    def _resolve_moves(self, moves: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Target cells (B, X) and which moves are refused (B, X) (room.md section 6).

        A move is refused when it leaves the room or enters an obstacle, enters a cell another
        robot holds (which covers swaps), or enters the cell a more urgent robot enters this step.
        """
        target = torch.gather(self._neighbours[self.pos], 2, moves.unsqueeze(-1)).squeeze(-1)
        moving = moves != STAY
        invalid = (target < 0) | ~self._free[target.clamp(min=0)]
        x, other = moves.shape[1], self._others
        into_held = ((target[:, :, None] == self.pos[:, None, :]) & other).any(2)
        # Two robots entering one cell: the one with less slack goes (ties: lower index), the
        # other is refused.
        slack = (self.horizon - self.t)[:, None] - self.distance_to_goal()
        rank = slack * (x + 1) + self._robot_index
        beats = (rank[:, None, :] < rank[:, :, None]) & other  # [b, i, j]: j goes before i
        same_target = ((target[:, :, None] == target[:, None, :]) & beats & moving[:, None, :]).any(2)
        refused = moving & (invalid | into_held | same_target)
        return target, refused

    def _mask(self, rows: torch.Tensor | None = None) -> torch.Tensor:
        """Per-branch masks (B, sum(nvec)) of every room (or of `rows`): phases and powers always
        allowed, moves by the rules of room.md section 6."""
        c = self.config
        pick = (lambda v: v) if rows is None else (lambda v: v[rows])  # noqa: E731
        pos, t, horizon, slot = pick(self.pos), pick(self.t), pick(self.horizon), pick(self.goal_slot)
        target = self._neighbours[pos]  # (B, X, 5)
        free = (target >= 0) & self._free[target.clamp(min=0)]
        held = target.unsqueeze(-1) == pos[:, None, None, :]  # (B, X, 5, X)
        valid = free & ~(held & self._others[:, None, :]).any(-1)
        # margin: steps to spare after this move; a move needs margin >= 0 (arrival by step N).
        to_goal = self._dist_flat[slot.unsqueeze(-1) * self.geometry.n_cells + target.clamp(min=0)]  # (B, X, 5)
        margin = (horizon - t - 1).clamp(min=0)[:, None, None] - to_goal
        # Keep `reserve_steps` of that slack while any move can: a refused move or a robot in
        # the way then costs a reserve step, not the arrival.
        best = torch.where(valid, margin, -(1 << 30)).amax(-1, keepdim=True)
        # A robot that can no longer arrive (no move on time) takes the moves that bring it closest
        # to its goal (`late_heads_home`); by room.md's rule alone it has none and may only stay.
        moves = valid & (margin >= best.clamp(None if c.late_heads_home else 0, c.reserve_steps))
        if c.make_way:
            moves = self._make_way(moves, valid & (margin >= 0), target, free, held, to_goal, horizon - t, slot)
        # A robot with nothing allowed (boxed in by others) may stay; the step may then be refused.
        moves[..., STAY] |= ~moves.any(-1)
        mask = torch.ones(len(pos), sum(c.nvec), dtype=torch.bool, **self._d)
        mask[:, self._move_slice] = moves.flatten(1)
        return mask

    def _make_way(
        self,
        moves: torch.Tensor,
        on_time: torch.Tensor,
        target: torch.Tensor,
        free: torch.Tensor,
        held: torch.Tensor,
        to_goal: torch.Tensor,
        left: torch.Tensor,
        slot: torch.Tensor,
    ) -> torch.Tensor:
        """`moves` (B, X, 5) with the way made for robots that cannot wait (`[room] make_way`);
        the rest are `_mask`'s own: the moves' cells (B, X, 5), which are free of obstacles, which
        robot holds each (B, X, 5, X), their distances to the robot's goal, the steps left (B).

        Robot i is stuck when every move that brings it a cell closer to its goal enters a cell
        another robot holds, with no more than `reserve_steps` of slack left (waiting now spends
        its reserve) and at least one (it can still arrive after waiting this step). The holder
        then moves off: its stay and its moves into i's way are masked, where it has another
        move, and where it ranks after i by the env's rule (more slack goes later; ties: higher
        index). The holder keeps to its own reserve where it can, and spends it where it must
        (`on_time`: the moves that still arrive, stepping aside in a head-on meeting). Per-robot
        masks alone let two robots park across a third's only way out, or meet head on, until one's
        slack is gone (README: where it departs from the spec)."""
        here = to_goal[..., STAY]  # (B, X): each robot's distance from its cell
        slack = left.unsqueeze(-1) - here
        forward = free & (to_goal == (here - 1).unsqueeze(-1))
        held_by = held & self._others[:, None, :]  # (B, X, 5, X): robot j holds robot i's target
        # (with no slack left, waiting for the holder is already too late: nothing is made way for)
        stuck = forward.any(-1) & ~(forward & ~held_by.any(-1)).any(-1)
        stuck &= (slack >= 1) & (slack <= self.config.reserve_steps)
        if not bool(stuck.any()):  # most steps of most rooms: the rest is not worth its cost
            return moves
        rank = slack * (len(self._robot_index) + 1) + self._robot_index
        kick = (forward.unsqueeze(-1) & held_by).any(2) & stuck.unsqueeze(-1)  # (B, i, j)
        kick &= rank[:, None, :] > rank[:, :, None]
        way = torch.where(forward, target, -2)  # (B, i, 5): the cells robot i needs
        blocks = (target[:, None, :, :, None] == way[:, :, None, None, :]).any(-1)  # (B, i, j, 5)
        # ... and backing away along i's way (closer to i's goal, no closer to its own) only meets
        # i again a step later
        n = self.geometry.n_cells
        to_goal_of_i = self._dist_flat[slot[:, :, None, None] * n + target[:, None].clamp(min=0)]  # (B, i, j, 5)
        backs = (to_goal_of_i < here[:, :, None, None]) & (to_goal >= here.unsqueeze(-1))[:, None]
        banned = ((blocks | backs) & kick.unsqueeze(-1)).any(1)  # (B, j, 5)
        keep, spend = moves & ~banned, on_time & ~banned  # within its reserve, or spending it
        spend = torch.where(spend.any(-1, keepdim=True), spend, moves)
        return torch.where(keep.any(-1, keepdim=True), keep, spend)

    def _channel_features(self, capacity: torch.Tensor) -> torch.Tensor:
        """Per cell (n_cells, 2M + 2), from the mean channel (geometry only, no fading draw): the
        single-robot capacity with all the power and aligned phases / 10 (`capacity`, float64 on the
        CPU: `best_single_capacity`, the bound's and the planner's C(c)), the
        RIS's share of the LOS amplitude sum_m |h_m| / (|h_d| + sum_m |h_m|), and cos, sin of the
        phase that aligns each sub-surface's cascade with the direct path (the best phase for a
        robot alone there is the codebook entry nearest it). Zero in obstacles."""
        model = self.model
        cascade, direct = model.cascade.cpu(), model.direct.cpu()
        capacity = capacity.clamp(min=0.0) / 10.0
        ris = cascade.abs().sum(1)
        share = ris / (ris + direct.abs()).clamp(min=1e-30)
        align = direct.angle().unsqueeze(1) - cascade.angle()  # (n_cells, M)
        table = torch.cat([capacity.unsqueeze(1), share.unsqueeze(1), align.cos(), align.sin()], 1).float()
        return (table * self._free.cpu().unsqueeze(1)).to(self.device)

    def _steps(self, rows: torch.Tensor | slice) -> torch.Tensor:
        """The steps the rate-aware planner plans each room's robots for: N less `reserve_steps`."""
        return (self.horizon[rows] - self.config.reserve_steps).clamp(min=1)

    def _plan_tables(self, which: torch.Tensor) -> None:
        """The rate-to-go tables of the rooms `which` (B,) resets (`_togo`): the rate-aware planner's
        programme (`programme.rate_to_go`) for each robot's goal, V_0 = 0 there and -inf elsewhere,
        by steps left up to N less `reserve_steps`."""
        rows = which.nonzero().squeeze(1)
        goals = self.goal[rows].reshape(-1)  # (R X,)
        steps = int(self._steps(rows).max())
        b, x, have, n = self._togo.shape
        if have < steps + 1:  # a longer horizon than any before: grow the table (the others keep theirs)
            grown = torch.full((b, x, steps + 1, n), -torch.inf, **self._d)
            grown[:, :, :have] = self._togo
            self._togo = grown
        first = torch.full((len(goals), n), -torch.inf, **self._d)
        first[torch.arange(len(goals), **self._d), goals] = 0.0
        self._togo[rows, :, 0] = first.view(len(rows), x, n)
        # one row at a time straight into the table (a whole-table buffer doubled the peak of a large reset)
        for s, value in enumerate(rate_to_go(self._capacity, self.geometry.nx, self.geometry.ny, first, steps), 1):
            self._togo[rows, :, s] = value.view(len(rows), x, n)

    def move_scores(self, rows: torch.Tensor | None = None) -> torch.Tensor:
        """With the plan observation: what the rate-aware planner ranks every robot's 5 moves by
        (B, X, 5) (or of the rooms `rows`, a (B,) mask): the entered cell's capacity plus the most
        rate it can still collect from there and be at its goal by step N less `reserve_steps`, the
        planner's own deadline (-inf where it cannot, or off the room: a robot whose refused moves spent
        that reserve sees every move at -inf, and the planner walks it home as `shortest` does)."""
        if self.config.observation != "plan":
            raise ValueError(f'move_scores needs room.observation = "plan", got {self.config.observation!r}')
        rows = torch.arange(self.batch_size[0], **self._d) if rows is None else rows.nonzero().squeeze(1)
        target = self._neighbours[self.pos[rows]]  # (R, X, 5), -1 outside the room
        left = (self._steps(rows) - self.t[rows] - 1).clamp(min=0)  # steps left after this one
        togo = self._togo[
            rows[:, None, None], self._robot_index[None, :, None], left[:, None, None], target.clamp(min=0)
        ]
        return torch.where(target >= 0, self._capacity[target.clamp(min=0)] + togo, -torch.inf)

    def _move_values(self, rows: torch.Tensor | None = None) -> torch.Tensor:
        """The plan observation's block (B, 5X): for every robot's 5 moves, how far its score
        (`move_scores`) lies below the best move's, / 10, floored at -1 (also where it cannot arrive)."""
        score = self.move_scores(rows)
        best = score.max(-1, keepdim=True).values
        below = torch.where(
            torch.isfinite(score) & torch.isfinite(best), score - best, torch.tensor(-torch.inf, **self._d)
        )
        return (below / 10.0).clamp(min=-1.0).flatten(1)

    def _observation(self, rows: torch.Tensor | None = None) -> torch.Tensor:
        c = self.config
        pick = (lambda v: v) if rows is None else (lambda v: v[rows])  # noqa: E731
        horizon = pick(self.horizon).float()
        pos = (self._centres[pick(self.pos)] / self._scale).flatten(1)
        goal = (self._centres[pick(self.goal)] / self._scale).flatten(1)
        left = ((horizon - pick(self.t).float()) / horizon).unsqueeze(1)
        phases = pick(self.phases).float() / max(c.n_phases - 1, 1)
        levels = pick(self.levels).float() / max(c.power_levels - 1, 1)
        rates = pick(self.rates).float() / 10.0
        parts = [pos, goal, left, phases, levels, rates]
        if c.observation != "base":
            # Markov for routing: the horizon N is not observed after the start, steps left / N alone
            # does not say how many steps are left; slack = steps left - geodesic distance to goal.
            steps_left = (horizon - pick(self.t).float()).unsqueeze(1)
            dist = self._dist_flat[pick(self.goal_slot) * self.geometry.n_cells + pick(self.pos)].float()
            parts += [(steps_left - dist) / 50.0, steps_left / 100.0]
        if c.observation == "plan":
            parts.append(self._move_values(rows))
        if self._cell_features is not None:
            target = self._neighbours[pick(self.pos)]  # (B, X, 5), -1 outside the room
            feats = self._cell_features[target.clamp(min=0)] * (target >= 0).unsqueeze(-1)
            parts.append(feats.flatten(1))
        return torch.cat(parts, dim=1)

    def neighbour_cells(self) -> torch.Tensor:
        """Target cell of every move of every robot (B, X, 5); -1 where it leaves the room."""
        return self._neighbours[self.pos]

    def draw_endpoint_sets(self, n: int) -> np.ndarray:
        """n endpoint sets (n, X, 4) in metres, drawn as a reset would (uniform, separated)."""
        starts, goals = self._draw_endpoints(torch.ones(n, dtype=torch.bool, **self._d))
        return np.concatenate(
            [self.geometry.centre(starts.cpu().numpy()), self.geometry.centre(goals.cpu().numpy())], -1
        )

    def distance_to_goal(self, cells: torch.Tensor | None = None) -> torch.Tensor:
        """Geodesic distance (cells) of each robot (or of `cells`, (B, X, ...)) to its goal."""
        cells = self.pos if cells is None else cells
        slot = self.goal_slot.reshape(self.goal_slot.shape + (1,) * (cells.dim() - 2))
        return self._dist_flat[slot * self.geometry.n_cells + cells]


__all__ = ["RoomEnv", "MOVES"]
