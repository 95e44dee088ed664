"""The branching (dueling) Q-network and the greedy / epsilon-greedy policies built on it.

Network (after BDQ, Tavakoli et al. 2018): a shared MLP trunk, an optional state-value head V,
and one head per action branch d with n_d outputs. All branch heads are one linear layer with
sum(n_d) outputs: that is the same function as D separate heads, in one matmul.

Output. torchrl's `DQNLoss` with `action_space="mult_one_hot"` computes the chosen joint value as
`(action_value * one_hot_action).sum(-1)`, i.e. the sum over branches of each branch's chosen
entry, and its double-DQN target as the target net's per-branch values at the online per-branch
argmax, summed. So the network writes per-branch values q_d whose sum is the joint Q:

    dueling:  q_d(s, a_d) = V(s) / D + A_d(s, a_d) - mean_a' A_d(s, a')
              sum_d q_d(s, a_d) = V(s) + sum_d (A_d(s, a_d) - mean A_d)      (design.md)
    plain:    q_d(s, a_d) = the head's output; sum_d q_d is the joint Q.

Because the joint Q is a sum, the joint argmax is the per-branch argmax (what `QValueModule`'s
mult_one_hot path takes). The centring `A - mean A` is one matmul with a fixed matrix.

Cells (`[learner] cell_embedding`, off by default). With a width E > 0 and the room's cell grid,
each robot's current cell (read back from the observation's first 2X entries, positions divided by
the room's size) indexes one learned table of E numbers per floor cell, shared by the robots; the
X vectors join the observation at the trunk's input. The rate a cell gives, and the phases best
there, change faster from cell to cell than a small MLP on the coordinates follows (room.md: the
wavelength is below the cell); a table holds one free value per cell.

Moves first (`[learner] moves_first`: off in `LearnerConfig`, on in deploy/local.toml). The phases act on the cells the robots
enter this step, chosen in the same step as the moves, and an additive Q has no move-by-phase term:
the phase heads must pick one set of phases for whatever move is taken. With `moves_first` the move
heads read the trunk alone; the phase and power heads read the trunk, the chosen moves (one-hot)
and, with a cell table, each robot's *entered* cell's vector (a second table: the cell a robot
stands in and the cell its phases are for are different roles); with the channel observation
(`[room] observation = "channel"`, or `"plan"`, which holds it), also its features of each robot's chosen move (the entered
cell's capacity, the RIS's share, each sub-surface's aligning phase). Acting takes the moves first (the
greedy ones under the mask), then the allocation at them; the loss takes the allocation at the
moves of the stored action, and the target at the moves its own argmax took (the learner passes
the action; torchrl's `DQNLoss`, which cannot, stays the definition of the additive network only).
The joint greedy is then moves-then-allocation, not the joint argmax: BDQ's and autoregressive
policies' usual approximation.

Phase alignment (`[learner] phase_alignment`, with `moves_first` and the channel observation). The
best phase of sub-surface l for robot r alone is the codebook entry nearest its aligning phase
phi_rl at the cell r enters (room.md; the observation's cos, sin); with several robots it is a
weighing of theirs. An MLP on (cos phi, sin phi) must learn that argmax, a product of its inputs
with each choice's angle, from rewards alone. With the switch each phase entry (l, j) adds
sum_r w_rl cos(theta_j - phi_rl), theta_j = 2 pi j / n_phases: a bilinear term whose weights w_rl
(one per robot and sub-surface) the allocation's hidden layer outputs, so only how much each
robot's alignment counts is learned. With `strongest_alignment` each entry also adds
w_l cos(theta_j - phi_*l), phi_*l robot *'s, the robot whose entered cell has the most single-robot
capacity: on the planner's paths, phases aligned for that robot alone (and the allocator's powers)
reach 0.999 of the allocator's sum-rate, though they agree with its phases only 55% of the time (the
optimum is flat); w_l (one per sub-surface) from the allocation's hidden layer. With
`strongest_power` (and the channel observation) the power entries of that robot add u_k per level k,
from the same layer: the top level to it and the lowest to the others, with its phases aligned for
it, reach 0.998 of the allocator's sum-rate on a learned policy's own paths, where the learned powers
gave the strongest robot the lowest level in 20% of the steps (bench/README.md).

Move values (`[learner] move_values`, with `moves_first` and the plan observation). The plan
observation holds, for each of every robot's moves, how far its rate-to-go on time lies below the
best move's (the rate-aware planner's single-robot programme; room.md section 7's switch). With the
switch each move entry (r, m) adds w_r v_rm, w_r (one per robot) from the trunk: how much the plan's
ranking counts in this state is learned, not the mapping from 5X inputs to 5X outputs.

Resolved moves (`[learner] resolve_moves`, with `moves_first`). Each robot's best move on its own
may enter the cell another robot's best move enters; the env then refuses one of them (room.md
section 6: the robot with less slack goes), the refused robot stays, and the step pays -10. The
masks are per branch and cannot say so, while the rate-aware planner, whose moves the demonstrations
are, resolves its conflicts before it moves: robots in index order, none entering a cell an earlier
one enters this step. With the switch the greedy moves are resolved the same way (robot i takes its
best allowed move whose cell no earlier robot's chosen move enters; with none left, its best allowed
one, which the env refuses; `policy.actions.resolved_moves`, the planner's own rule); the allocation
is computed at them, and `make_q_policy`'s `BranchGreedy` and the double-DQN target's argmax are
taken on `greedy_values` (each robot's resolved move alone left among its moves).
`forward`'s values stay each allowed entry's own, so an explored move is valued as it is (its
initial priority, its margin), not as a masked entry. Where no two greedy moves meet, the resolved
moves are the per-robot argmax's.

The step's reward (`[learner] allocation_reward`, with `moves_first`). The phases and powers act on
the rate of the step they are chosen in and on nothing after it (the next cells are the moves'), so
the advantage of one allocation over another at the same state and moves is exactly the difference
of their step rewards, without the bootstrap's noise. With the switch a baseline head b(s, m) on the
allocation's hidden layer and the chosen phase and power advantages (centred per branch) predict
r_t, and the learner regresses that on the transition's own r_t beside the TD loss.

Masks. The network reads "action_mask" (per-branch masks concatenated in branch order) and sets
masked entries to `MASKED_VALUE`, so greedy acting, the double-DQN target argmax (the loss runs
the network on the "next" sub-tensordict, which carries ("next", "action_mask")) and the plain max
target all honour them. A branch with no allowed entry (should never happen) is treated as fully
allowed rather than producing a degenerate argmax.

Ties. `BranchGreedy` (the policy's argmax) takes exactly one entry per branch, the lowest of
tied ones; the explore policy (joint or per-branch, `make_explore_policy`) draws under the same
"allowed" mask, so every action is one valid choice per branch.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import MultiOneHot
from torchrl.modules import EGreedyModule, QValueModule

from risnoma.policy.actions import MOVES, allowed, resolved_moves
from risnoma.policy.config import EXPLORE_MODES, ExploreMode, LearnerConfig
from risnoma.policy.explore import BranchEGreedyModule
from risnoma.policy.room_config import move_feature_width, observation_dim

# Finite (not -inf / finfo.min) so that masked_value * 0 stays 0 and sums stay finite.
MASKED_VALUE = -1.0e9


def _block_matrices(nvec: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Return (membership [N, D], centring [N, N]) for branch sizes `nvec`, N = sum(nvec)."""
    n, d = sum(nvec), len(nvec)
    member = torch.zeros(n, d)
    start = 0
    for b, size in enumerate(nvec):
        member[start : start + size, b] = 1.0
        start += size
    mean = member @ (member / member.sum(0, keepdim=True)).T  # block-diagonal 1/n_d
    return member, torch.eye(n) - mean


class ConvStack(nn.Module):
    """The paper's convolutional layers before its dense ones: 1-D convolutions over the trunk's input
    read as one channel of length `width` (kernel 3, stride 2, padding 1: each layer halves the
    length), a ReLU after each, flattened. Any leading batch dimensions."""

    def __init__(self, width: int, channels: Sequence[int]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        length, before = int(width), 1
        for c in channels:
            layers += [nn.Conv1d(before, int(c), kernel_size=3, stride=2, padding=1), nn.ReLU()]
            length, before = (length - 1) // 2 + 1, int(c)
        self.layers = nn.Sequential(*layers)
        self.out_width = length * before

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        return self.layers(x.reshape(-1, 1, x.shape[-1])).reshape(*lead, self.out_width)


def _strongest(features: torch.Tensor) -> torch.Tensor:
    """The robot [...] whose chosen move's features [..., X, 2M + 2] hold the most single-robot
    capacity (their first entry; the lowest of tied robots)."""
    return features[..., 0].argmax(-1)


class BranchingQNet(nn.Module):
    """Branching Q-network: `forward(observation, action_mask[, action]) -> per-branch action values`.

    Args:
        obs_dim: length of the observation vector.
        nvec: number of choices in each action branch, in branch order.
        hidden: widths of the shared trunk layers.
        dueling: with a V head and centred advantages (else plain per-branch Q heads).
        cells: (robots X, cells along x, cells along y) of the room, for `embed` > 0 or `moves_first`.
        embed: width of each floor cell's learned vector (0: none, the observation alone).
        moves_first: the phase and power heads see the chosen moves (see the module docstring).
        phase_alignment: with `moves_first` and the channel observation, each phase entry adds the
            weighted alignment of its angle with the robots' aligning phases (the module docstring).
        conv: channels of the convolutional layers before the dense trunk (`ConvStack`, the paper's
            three convolutional layers and two dense ones); empty: the dense trunk alone.
        move_values: with `moves_first` and the plan observation, each move entry adds w_r times
            the observation's value of that move (the module docstring).
        step_reward: with `moves_first`, a baseline head b(s, m) on the allocation's hidden layer,
            so that `values_and_step_reward` predicts the step's reward (the module docstring).
        strongest_alignment: with `phase_alignment`, each phase entry also adds w_l times its
            alignment with the strongest entered cell's aligning phase (the module docstring).
        strongest_power: with `moves_first` and the channel observation, the power entries of the
            robot entering the most capacity also add u_k per level k (the module docstring).
    """

    _centre: torch.Tensor  # buffers (register_buffer)
    _member: torch.Tensor
    _moves: torch.Tensor
    _angles: torch.Tensor  # [2, n_phases]: cos, sin of each phase choice (with phase_alignment)
    _allocation: torch.Tensor  # [sum(nvec)]: 1 on the phase and power entries

    def __init__(
        self,
        obs_dim: int,
        nvec: Sequence[int],
        hidden: Sequence[int] = (256, 256),
        dueling: bool = True,
        cells: tuple[int, int, int] | None = None,
        embed: int = 0,
        moves_first: bool = False,
        phase_alignment: bool = False,
        conv: Sequence[int] = (),
        move_values: bool = False,
        step_reward: bool = False,
        strongest_alignment: bool = False,
        strongest_power: bool = False,
        resolve_moves: bool = False,
    ) -> None:
        super().__init__()
        if obs_dim < 1 or not nvec or min(nvec) < 1:
            raise ValueError(f"bad network shape: obs_dim={obs_dim}, nvec={tuple(nvec)}")
        self.obs_dim, self.nvec, self.dueling = int(obs_dim), tuple(int(n) for n in nvec), bool(dueling)
        width = self.obs_dim
        self.cells: tuple[int, int, int] | None = None
        self.embed: nn.Embedding | None = None
        if embed > 0 or moves_first:
            if cells is None or min(cells) < 1 or 2 * cells[0] > self.obs_dim:
                raise ValueError(
                    f"a cell embedding needs the room's (robots, nx, ny), and so does moves_first; got {cells}"
                )
            self.cells = (int(cells[0]), int(cells[1]), int(cells[2]))
        if embed > 0:
            assert self.cells is not None
            self.embed = nn.Embedding(self.cells[1] * self.cells[2], int(embed))
            nn.init.normal_(self.embed.weight, std=0.1)
            width += self.cells[0] * int(embed)
        layers: list[nn.Module] = []
        if conv:
            if min(conv) < 1:
                raise ValueError(f"bad convolution channels: {tuple(conv)}")
            stack = ConvStack(width, conv)
            layers.append(stack)
            width = stack.out_width
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        self.trunk = nn.Sequential(*layers)
        # (first, last) entry of the move branches when the allocation sees the moves
        self.move_entries: tuple[int, int] | None = None
        self.move_features = 0  # with the channel observation: its features per move
        self.entered: nn.Embedding | None = None
        self.allocation: nn.Sequential | None = None
        self.alignment: nn.Linear | None = None  # the weights w_rl from the allocation's hidden layer
        self.strongest: nn.Linear | None = None  # and w_l, the strongest robot's (strongest_alignment)
        if strongest_alignment and not phase_alignment:
            raise ValueError("strongest_alignment needs phase_alignment")
        if strongest_power and not moves_first:
            raise ValueError("strongest_power needs moves_first")
        self.power_bonus: nn.Linear | None = None  # u_k, the strongest robot's levels (strongest_power)
        self.move_weights: nn.Linear | None = None  # the weights w_r of the plan's move values, from the trunk
        if phase_alignment and not moves_first:
            raise ValueError("phase_alignment needs moves_first")
        if move_values and not moves_first:
            raise ValueError("move_values needs moves_first")
        if step_reward and not moves_first:
            raise ValueError("step_reward needs moves_first")
        if resolve_moves and not moves_first:
            raise ValueError("resolve_moves needs moves_first")
        self.resolve_moves = bool(resolve_moves)
        self.reward_base: nn.Linear | None = None  # b(s, m), from the allocation's hidden layer
        if moves_first:
            assert self.cells is not None
            robots, d = self.cells[0], len(self.nvec)
            if d < 2 * robots or any(n != len(MOVES) for n in self.nvec[d - 2 * robots : d - robots]):
                raise ValueError(f"moves_first needs room.md's branches (M phase, X move, X power); got {self.nvec}")
            lo = sum(self.nvec[: d - 2 * robots])
            self.move_entries = (lo, lo + len(MOVES) * robots)
            self.heads = nn.Linear(width, len(MOVES) * robots)
            seen = width + len(MOVES) * robots  # the trunk's output and the moves' one-hots
            n_sub = d - 2 * robots
            if self.obs_dim in (
                observation_dim(o, robots, n_sub) for o in ("channel", "plan")
            ):  # and the chosen moves' channel features
                self.move_features = move_feature_width(n_sub)
                seen += robots * self.move_features
            if embed > 0:  # and the cell each robot enters, from a table of its own
                self.entered = nn.Embedding(self.cells[1] * self.cells[2], int(embed))
                nn.init.normal_(self.entered.weight, std=0.1)
                seen += robots * int(embed)
            self.allocation = nn.Sequential(
                nn.Linear(seen, width), nn.ReLU(), nn.Linear(width, sum(self.nvec) - len(MOVES) * robots)
            )
            if phase_alignment:
                if not self.move_features:
                    raise ValueError(
                        f"phase_alignment needs the channel observation (length "
                        f"{observation_dim('channel', robots, n_sub)}); got an observation of {self.obs_dim}"
                    )
                self.alignment = nn.Linear(width, robots * n_sub)
                if strongest_alignment:
                    self.strongest = nn.Linear(width, n_sub)
                angles = 2 * torch.pi * torch.arange(self.nvec[0]) / self.nvec[0]
                self.register_buffer("_angles", torch.stack([angles.cos(), angles.sin()]), persistent=False)
            if step_reward:
                self.reward_base = nn.Linear(width, 1)
            if strongest_power:
                if not self.move_features:
                    raise ValueError(
                        f"strongest_power needs the channel observation (length "
                        f"{observation_dim('channel', robots, n_sub)}); got an observation of {self.obs_dim}"
                    )
                self.power_bonus = nn.Linear(width, self.nvec[-1])
            if move_values:
                if self.obs_dim != observation_dim("plan", robots, n_sub):
                    raise ValueError(
                        f"move_values needs the plan observation (length {observation_dim('plan', robots, n_sub)}); "
                        f"got an observation of {self.obs_dim}"
                    )
                self.move_weights = nn.Linear(width, robots)
                nn.init.zeros_(self.move_weights.weight)
                nn.init.zeros_(self.move_weights.bias)
        else:
            self.heads = nn.Linear(width, sum(self.nvec))
        self.value = nn.Linear(width, 1) if self.dueling else None
        member, centre = _block_matrices(self.nvec)
        self.register_buffer("_centre", centre, persistent=False)
        self.register_buffer("_member", member, persistent=False)
        self.register_buffer("_moves", torch.tensor(MOVES, dtype=torch.long), persistent=False)
        allocation = torch.ones(sum(self.nvec))  # 1 on the phase and power entries, 0 on the moves'
        if self.move_entries is not None:
            allocation[self.move_entries[0] : self.move_entries[1]] = 0.0
        self.register_buffer("_allocation", allocation, persistent=False)

    def q_values(
        self, observation: torch.Tensor, action_mask: torch.Tensor | None = None, action: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Unmasked per-branch values [..., sum(nvec)]; their per-branch picks sum to the joint Q.

        With `moves_first`, the phase and power entries are those at the moves of `action` (a multi
        one-hot: what the loss trains at) or, without one, at the greedy moves under `action_mask`
        (with every fully masked branch opened, as `forward` passes it)."""
        return self._q_values(observation, action_mask, action)[0]

    def _q_values(
        self, observation: torch.Tensor, action_mask: torch.Tensor | None, action: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """`q_values`, the advantages in it (centred per branch; without dueling, the entries) and
        the allocation's hidden layer (with `moves_first`, else None)."""
        z = self.trunk(self._with_cells(observation) if self.embed is not None else observation)
        hidden = None
        if self.move_entries is None:
            out = self.heads(z)
        else:
            out, hidden = self._moves_then_allocation(observation, z, action_mask, action)
        if self.value is None:
            return out, out, hidden
        # V/D on every entry: summing one entry per branch gives V + sum_d (A_d - mean A_d).
        advantages = out @ self._centre
        return advantages + self.value(z) / len(self.nvec), advantages, hidden

    def _cell_index(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Each robot's cell (i, j) [..., X], read back from the observation's positions."""
        assert self.cells is not None
        robots, nx, ny = self.cells
        pos = observation[..., : 2 * robots]
        # positions are cell centres / room size: (i + 0.5) / nx; floor(x nx) is i
        i = (pos[..., 0::2] * nx).floor().clamp(0, nx - 1).long()
        j = (pos[..., 1::2] * ny).floor().clamp(0, ny - 1).long()
        return i, j

    def _with_cells(self, observation: torch.Tensor) -> torch.Tensor:
        """The observation and each robot's cell vector: [..., obs_dim + X E]."""
        assert self.embed is not None and self.cells is not None
        i, j = self._cell_index(observation)
        vectors = self.embed(i * self.cells[2] + j).flatten(-2)
        return torch.cat([observation, vectors.to(observation.dtype)], dim=-1)

    def move_cells(self, observation: torch.Tensor) -> torch.Tensor:
        """The flat cell i ny + j [..., X, 5] each robot enters by each of its moves (a move off the
        grid stays at the edge; the env refuses it, and the mask forbids it)."""
        assert self.cells is not None
        _, nx, ny = self.cells
        i, j = self._cell_index(observation)
        i = (i.unsqueeze(-1) + self._moves[:, 0]).clamp(0, nx - 1)
        return i * ny + (j.unsqueeze(-1) + self._moves[:, 1]).clamp(0, ny - 1)

    def entered_cells(self, observation: torch.Tensor, moves: torch.Tensor) -> torch.Tensor:
        """The flat cell [..., X] each robot enters by its move index `moves` [..., X] (`move_cells`)."""
        return self.move_cells(observation).gather(-1, moves.unsqueeze(-1)).squeeze(-1)

    def chosen_move_features(self, observation: torch.Tensor, moves: torch.Tensor) -> torch.Tensor:
        """The channel observation's features of each robot's move `moves` [..., X]: [..., X, 2M + 2]
        (the observation ends with them, robot by robot, move by move)."""
        robots, width = moves.shape[-1], self.move_features
        block = observation[..., -len(MOVES) * robots * width :]
        block = block.reshape(*block.shape[:-1], robots, len(MOVES), width)
        return block.gather(-2, moves[..., None, None].expand(*moves.shape, 1, width)).squeeze(-2)

    def _moves_then_allocation(
        self, observation: torch.Tensor, z: torch.Tensor, mask: torch.Tensor | None, action: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`moves_first`'s entries in branch order: the move heads on the trunk, then the phase and
        power heads on the trunk, the moves (`action`'s, else the greedy ones) and the cells they enter;
        and the allocation's hidden layer."""
        assert self.move_entries is not None and self.allocation is not None and self.cells is not None
        lo, hi = self.move_entries
        robots = self.cells[0]
        moves = self.heads(z)  # [..., 5X]
        if self.move_weights is not None:
            moves = moves + self._valued(observation, z)
        if action is not None:
            # (the replay's batches carry it as bool, which argmax refuses)
            chosen = action[..., lo:hi].to(torch.uint8).reshape(*moves.shape[:-1], robots, len(MOVES)).argmax(-1)
        else:
            grid = moves.detach().reshape(*moves.shape[:-1], robots, len(MOVES))
            if mask is not None:  # as `forward` opens it: a robot with no allowed move may take any
                grid = grid.masked_fill(~mask[..., lo:hi].to(torch.bool).reshape(grid.shape), float("-inf"))
            # [..., X]: the lowest of tied moves, as `BranchArgmax`
            chosen = resolved_moves(grid, self.move_cells(observation))[0] if self.resolve_moves else grid.argmax(-1)
        seen = [z, nn.functional.one_hot(chosen, len(MOVES)).flatten(-2).to(z.dtype)]
        if self.entered is not None:
            seen.append(self.entered(self.entered_cells(observation, chosen)).flatten(-2).to(z.dtype))
        features = self.chosen_move_features(observation, chosen) if self.move_features else None  # [..., X, 2M + 2]
        if features is not None:
            seen.append(features.flatten(-2))
        hidden = self.allocation[1](self.allocation[0](torch.cat(seen, -1)))
        rest = self.allocation[2](hidden)
        first = None  # [..., X]: one-hot of the robot entering the most capacity (both rules read it)
        if features is not None and (self.strongest is not None or self.power_bonus is not None):
            first = nn.functional.one_hot(_strongest(features), robots).to(hidden.dtype)
        if self.alignment is not None and features is not None:
            rest = torch.cat([rest[..., :lo] + self._aligned(features, hidden, first), rest[..., lo:]], -1)
        if self.power_bonus is not None and first is not None:  # u_k on the strongest robot's levels
            bonus = first.unsqueeze(-1) * self.power_bonus(hidden).unsqueeze(-2)  # [..., X, L]
            rest = torch.cat([rest[..., :lo], rest[..., lo:] + bonus.flatten(-2)], -1)
        return torch.cat([rest[..., :lo], moves, rest[..., lo:]], -1), hidden

    def _valued(self, observation: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Each move entry's w_r v_rm [..., 5X], robot by robot: the plan observation's move values
        (the 5X entries just before the channel block) weighed by robot r's w_r from the trunk."""
        assert self.move_weights is not None and self.cells is not None
        width = len(MOVES) * self.cells[0]
        end = self.obs_dim - width * self.move_features
        values = observation[..., end - width : end].reshape(*observation.shape[:-1], self.cells[0], len(MOVES))
        return (values * self.move_weights(z).unsqueeze(-1)).flatten(-2)

    def _aligned(self, features: torch.Tensor, hidden: torch.Tensor, first: torch.Tensor | None) -> torch.Tensor:
        """Each phase entry's sum_r w_rl cos(theta_j - phi_rl): [..., M n_phases], sub-surface by
        sub-surface, from the chosen moves' features [..., X, 2M + 2] (capacity, share, cos phi_rl
        for l = 1..M, sin phi_rl for l = 1..M) and the allocation's hidden layer; with
        `strongest_alignment`, plus w_l cos(theta_j - phi_*l), * the robot `first` [..., X] marks."""
        assert self.alignment is not None
        n_sub = (self.move_features - 2) // 2
        phi = torch.stack([features[..., 2 : 2 + n_sub], features[..., 2 + n_sub :]], -1)  # [..., X, M, 2]
        cosines = phi @ self._angles  # [..., X, M, n_phases]: cos phi cos theta_j + sin phi sin theta_j
        weights = self.alignment(hidden).reshape(*features.shape[:-1], n_sub, 1)  # [..., X, M, 1]
        aligned = (weights * cosines).sum(-3)  # [..., M, n_phases]
        if self.strongest is not None and first is not None:  # and the robot entering the most capacity
            own = (first[..., None, None] * cosines).sum(-3)  # [..., M, n_phases]
            aligned = aligned + self.strongest(hidden).unsqueeze(-1) * own
        return aligned.flatten(-2)

    def chosen_per_branch(self, values: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Each branch's entry of `values` [..., sum(nvec)] at the multi one-hot `action`: [..., D]
        (their sum is the joint Q)."""
        return (values * action.to(values.dtype)) @ self._member

    def forward(
        self, observation: torch.Tensor, action_mask: torch.Tensor, action: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Per-branch values with masked entries set to `MASKED_VALUE`, below every allowed one
        (with `moves_first`, the allocation's at the moves of `action`, else at the greedy moves)."""
        mask = self._opened(action_mask)
        return self._masked(self.q_values(observation, mask, action), mask)  # (moves_first: greedy moves under it)

    def greedy_values(
        self, observation: torch.Tensor, action_mask: torch.Tensor, values: torch.Tensor | None = None
    ) -> torch.Tensor:
        """`forward`'s values (`values`, where the caller has them) and, with `resolve_moves`, each
        robot's move entries other than its resolved move at `MASKED_VALUE`: what the per-branch argmax
        of the greedy action (the policy's, the double-DQN target's) is taken on. The resolved moves
        are read off the values' own move entries (a robot's entries differ from its move heads' by
        one constant), so no second pass of the network is made."""
        if values is None:
            values = self(observation, action_mask)
        if not self.resolve_moves:
            return values
        assert self.move_entries is not None and self.cells is not None
        lo, hi = self.move_entries
        moves = values[..., lo:hi].reshape(*values.shape[:-1], self.cells[0], len(MOVES))
        moves = moves.masked_fill(moves <= MASKED_VALUE / 2, float("-inf"))
        chosen = resolved_moves(moves, self.move_cells(observation))[0]
        picked = nn.functional.one_hot(chosen, len(MOVES)).flatten(-2).to(torch.bool)
        resolved = values[..., lo:hi].masked_fill(~picked, MASKED_VALUE)
        return torch.cat([values[..., :lo], resolved, values[..., hi:]], -1)

    def values_and_step_reward(
        self, observation: torch.Tensor, action_mask: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`forward`'s values at `action`'s moves, and the step's own reward they predict [...]:
        b(s, m) + the chosen phase and power entries' advantages (`step_reward`; the module docstring)."""
        if self.reward_base is None:
            raise RuntimeError("values_and_step_reward needs a network built with step_reward")
        mask = self._opened(action_mask)
        q, advantages, hidden = self._q_values(observation, mask, action)
        assert hidden is not None
        chosen = (advantages * action.to(advantages.dtype) * self._allocation).sum(-1)
        return self._masked(q, mask), self.reward_base(hidden).squeeze(-1) + chosen

    def _opened(self, action_mask: torch.Tensor) -> torch.Tensor:
        """The mask as bool, a branch with nothing allowed opened whole: it would make every entry tie
        (what `policy.actions.allowed` does, here in two matmuls instead of a loop over branches)."""
        mask = action_mask.to(torch.bool)
        dead = (mask.to(self._member.dtype) @ self._member) == 0  # [..., D]: branches with nothing allowed
        return mask | ((dead.to(self._member.dtype) @ self._member.T) > 0)

    @staticmethod
    def _masked(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Masked entries at `MASKED_VALUE`; allowed values kept above it (a network of huge weights
        could go below it and make a masked entry the argmax; no trained network comes near -5e8)."""
        return torch.where(mask, q.clamp(min=MASKED_VALUE / 2), torch.full_like(q, MASKED_VALUE))


class BranchArgmax:
    """Per-branch greedy choice as a multi one-hot: exactly one entry per branch, the lowest of
    tied ones (`torch.argmax` returns the first maximum). One pass for every branch: the values
    laid into a [..., D, max n_d] grid padded with -inf, one argmax, one scatter.

    Args:
        nvec: branch sizes in branch order.
    """

    def __init__(self, nvec: Sequence[int]) -> None:
        self.nvec = [int(n) for n in nvec]
        self.width = max(self.nvec)
        self._slots = torch.cat([torch.arange(n) + d * self.width for d, n in enumerate(self.nvec)])
        self._starts = torch.tensor([sum(self.nvec[:d]) for d in range(len(self.nvec))])

    def __call__(self, value: torch.Tensor) -> torch.Tensor:
        """value [..., sum(nvec)] -> long multi one-hot of the same shape."""
        if self._slots.device != value.device:
            self._slots, self._starts = self._slots.to(value.device), self._starts.to(value.device)
        grid = value.new_full((*value.shape[:-1], len(self.nvec) * self.width), float("-inf"))
        grid[..., self._slots] = value
        chosen = grid.view(*value.shape[:-1], len(self.nvec), self.width).argmax(-1) + self._starts
        return torch.zeros(value.shape, dtype=torch.long, device=value.device).scatter_(-1, chosen, 1)


class BranchGreedy(QValueModule):
    """torchrl's `QValueModule` on a multi one-hot space, with exactly one choice per branch.

    torchrl 0.14's `QValueModule._one_hot` marks every maximum (`value == value.max(...)`), so
    tied values (an all-zero network ties everything) give several ones in a branch, which the
    env cannot execute and `DQNLoss`'s double-DQN target sums. Here a tie goes to the lowest
    index (`torch.argmax` returns the first maximum), deterministically; nothing else changes.
    """

    @staticmethod
    def _one_hot(value: torch.Tensor) -> torch.Tensor:
        return nn.functional.one_hot(value.argmax(-1), value.shape[-1]).to(torch.long)

    def _mult_one_hot(self, value: torch.Tensor, support: torch.Tensor | None = None) -> torch.Tensor:
        """`BranchArgmax` of every branch at once (torchrl loops over the branches: 3 ops each)."""
        if getattr(self, "_argmax", None) is None:
            self._argmax = BranchArgmax(self.var_nums)
        return self._argmax(value)


def build_network(
    cfg: LearnerConfig, obs_dim: int, nvec: Sequence[int], cells: tuple[int, int, int] | None = None
) -> BranchingQNet:
    """The network `cfg` names, for a room of `obs_dim`, `nvec` and `cells` (`RoomConfig.cells`):
    the one function the learner and the actors build it with, so their weights always fit."""
    return BranchingQNet(
        obs_dim,
        nvec,
        cfg.hidden,
        cfg.dueling,
        cells=cells,
        embed=cfg.cell_embedding,
        moves_first=cfg.moves_first,
        phase_alignment=cfg.phase_alignment,
        conv=cfg.conv_channels,
        move_values=cfg.move_values,
        step_reward=cfg.allocation_reward > 0,
        strongest_alignment=cfg.strongest_alignment,
        strongest_power=cfg.strongest_power,
        resolve_moves=cfg.resolve_moves,
    )


def make_q_policy(net: BranchingQNet, spec: MultiOneHot | None = None) -> TensorDictSequential:
    """Greedy masked policy: reads "observation", "action_mask"; writes "action_value", "action"
    (multi one-hot, long) and "chosen_action_value" (with `resolve_moves`, also "greedy_value", the
    values its argmax is taken on). This is the value network `DQNLoss` trains."""
    spec = spec if spec is not None else MultiOneHot(net.nvec)
    values = TensorDictModule(net, in_keys=["observation", "action_mask"], out_keys=["action_value"])
    if not net.resolve_moves:
        return TensorDictSequential(
            values, BranchGreedy(action_space="mult_one_hot", var_nums=list(net.nvec), spec=spec)
        )
    # The resolved moves: the argmax is taken on "greedy_value" (a function, not a module: the value
    # network's parameters, which the loss and checkpoints name, stay those of `values`); "action_value"
    # keeps every allowed entry's own value (torchrl's `action_mask_key` would write the masked ones there)
    greedy = TensorDictModule(
        lambda values, observation, mask: net.greedy_values(observation, mask, values),
        in_keys=["action_value", "observation", "action_mask"],
        out_keys=["greedy_value"],
    )
    qvalue = BranchGreedy(
        action_space="mult_one_hot", var_nums=list(net.nvec), spec=spec, action_value_key="greedy_value"
    )
    return TensorDictSequential(values, greedy, qvalue)


def make_explore_policy(
    q_policy: TensorDictSequential,
    spec: MultiOneHot,
    eps_init: float = 1.0,
    eps_end: float = 0.05,
    annealing_num_steps: int = 10_000,
    mode: ExploreMode = "joint",
) -> tuple[TensorDictSequential, EGreedyModule | BranchEGreedyModule]:
    """Epsilon-greedy on top of `q_policy`, drawing under "explore_mask": the mask with a fully
    masked branch opened (as the network treats it; `spec.rand()` cannot draw from a branch with
    nothing allowed).

    mode "joint": with probability eps the whole joint action is replaced by one drawn uniformly
    over the masked choices of every branch (torchrl's `EGreedyModule` with `action_mask_key`,
    which calls `spec.update_mask` before `spec.rand()`). mode "branch": each branch on its own,
    with probability eps, is re-drawn uniformly among its allowed entries, the others keeping
    their greedy choice (`policy.explore.BranchEGreedyModule`).

    Returns the policy and the exploration module (its `eps` buffer; `.step(frames)` anneals it).
    """
    if mode not in EXPLORE_MODES:
        raise ValueError(f"explore mode must be one of {', '.join(map(repr, EXPLORE_MODES))}; got {mode!r}")
    kwargs: dict[str, Any] = dict(
        eps_init=eps_init,
        eps_end=eps_end,
        annealing_num_steps=max(1, int(annealing_num_steps)),
        action_key="action",
        action_mask_key="explore_mask",
    )
    egreedy: EGreedyModule | BranchEGreedyModule
    if mode == "joint":
        egreedy = EGreedyModule(spec=spec.clone(), **kwargs)
    else:
        egreedy = BranchEGreedyModule(spec.clone(), device=spec.device, **kwargs)
    nvec = list(spec.nvec)
    opened = TensorDictModule(lambda mask: allowed(mask, nvec), in_keys=["action_mask"], out_keys=["explore_mask"])
    return TensorDictSequential(q_policy, opened, egreedy), egreedy
