"""The agent's configuration (the [learner] table): one typed dataclass, read by the learner (both
trainers) and by the actors, which build the same network and discount (so it lives with the
shared policy, not in a role).

The paper's four algorithms are switches of the same code (`algo`): `dqn` (plain heads, max
target), `double` (double-DQN target), `dueling` (dueling heads), `d3qn` (both; the default).
"""

from __future__ import annotations

import typing
from dataclasses import dataclass, fields
from typing import Annotated, Literal

import tyro

from risnoma.bus.wire.transition import MAX_STEPS

Algo = Literal["d3qn", "double", "dueling", "dqn"]
# how actors and the single-process trainer explore (`policy.network.make_explore_policy`)
ExploreMode = Literal["joint", "branch"]
EXPLORE_MODES: tuple[str, ...] = typing.get_args(ExploreMode)
# how the demonstrating planner picks each step's phases and powers (`actors.room.policies.RateAwarePolicy`)
DemoAllocation = Literal["search", "strongest"]
DEMO_ALLOCATIONS: tuple[str, ...] = typing.get_args(DemoAllocation)


def check_choice(name: str, value: object, choices: tuple[str, ...]) -> None:
    """Refuse a `value` of `name` that is not one of `choices`: one ValueError naming them."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}; got {value!r}")


# algo -> (dueling heads, double-DQN target)
ALGOS: dict[str, tuple[bool, bool]] = {
    "dqn": (False, False),
    "double": (False, True),
    "dueling": (True, False),
    "d3qn": (True, True),
}


@dataclass
class LearnerConfig:
    """Network, loss and optimiser settings of the D3QN learner (the buffer's are `replay.config.ReplayConfig`)."""

    algo: Algo = "d3qn"
    """which of the paper's algorithms: d3qn (dueling + double), double, dueling or dqn"""
    hidden: tuple[int, ...] = (256, 256)
    """widths of the shared MLP trunk"""
    conv_channels: Annotated[
        tuple[int, ...], tyro.conf.arg(help_behavior_hint="(default: none, the dense trunk alone)")
    ] = ()
    """the paper's network: 1-D convolutional layers, one per number (its channels; kernel 3, stride
    2), over the trunk's input before its dense layers (`policy.network.ConvStack`; the paper: three,
    then two dense, e.g. 8 8 8)"""
    cell_embedding: int = 0
    """width of a learned vector per floor cell, looked up at each robot's current cell and fed to
    the trunk beside the observation (`policy.network.BranchingQNet`); 0: none, the observation alone"""
    moves_first: bool = False
    """the phase and power heads see the moves chosen in the same step (one-hot) and, with a cell
    table, the cells the robots enter (a table of their own): acting takes the moves first, then the
    phases and powers at them, and the loss trains them at the moves taken
    (`policy.network.BranchingQNet`); false: every branch reads the trunk alone (an additive Q)"""
    phase_alignment: bool = False
    """with `moves_first` and the channel observation: each phase choice j of sub-surface l also
    scores sum_r w_rl cos(theta_j - phi_rl), phi_rl the aligning phase of sub-surface l at the cell
    robot r enters (the observation's feature), w_rl learned from the allocation's hidden layer
    (how much robot r's alignment counts there); false: the phase heads read those features as plain
    inputs (`policy.network.BranchingQNet`)"""
    strongest_alignment: bool = False
    """with `phase_alignment`: each phase choice of sub-surface l also scores w_l cos(theta_j - phi_*l),
    phi_*l the aligning phase at the entered cell of the robot whose cell has the most single-robot
    capacity (the channel features' first entry), w_l from the allocation's hidden layer: phases
    aligned for the strongest robot reach 0.999 of the allocator's sum-rate on the planner's paths
    (bench/README.md); false: the network weighs the robots' alignments itself"""
    strongest_power: bool = False
    """with `moves_first` and the channel observation: each power level k of the robot whose entered
    cell has the most single-robot capacity also scores u_k, u (one per level) from the allocation's
    hidden layer: all the top level to that robot and the lowest to the others, with its phases
    aligned for it, reaches 0.998 of the allocator's sum-rate on the learned paths (bench/README.md);
    false: the power heads find that robot themselves"""
    move_values: bool = False
    """with `moves_first` and the plan observation: each move entry of robot r also scores w_r v_rm,
    v_rm the observation's value of that move (its rate-to-go below the best move's, the rate-aware
    planner's programme), w_r learned from the trunk; false: the move heads read those values as
    plain inputs (`policy.network.BranchingQNet`)"""
    resolve_moves: bool = False
    """with `moves_first`: the greedy moves are resolved as the rate-aware planner (the demonstrator)
    resolves its own: robots in index order, each taking its best allowed move whose cell no earlier
    robot's chosen move enters this step, so that no greedy move is refused for entering the cell of
    another's (room.md section 6); acting and the double-DQN target's argmax take them. false: each
    robot's best move on its own, colliding or not (`policy.network.BranchingQNet`)"""
    allocation_reward: float = 0.0
    """with `moves_first`: weight of a second loss on the phase and power heads, regressing the step's
    own reward r_t (the transition's next.original_reward) on a baseline b(s, m) from the
    allocation's hidden layer plus the chosen phase and power entries (their advantages, centred per
    branch as the dueling heads are). Phases and powers act on this step's rate alone, never on where
    the robots go next, so their Q advantages are exactly r_t's: this target has no bootstrap noise.
    0: off, the TD loss alone trains them (`policy.network.BranchingQNet.step_reward`)"""
    lr: float = 5e-4
    """Adam learning rate (the first update's, with `lr_decay_updates`)"""
    lr_decay_updates: int = 0
    """decay the learning rate linearly from `lr` to `lr * lr_final` over this many updates, then
    keep it there (torch's `LinearLR`, stepped every update); 0: a constant `lr`"""
    lr_final: float = 0.1
    """with `lr_decay_updates`: the learning rate it ends at, as a fraction of `lr`"""
    gamma: float = 0.9
    """discount factor of the TD target (the paper's 0.9)"""
    n_steps: int = 1
    """n-step returns (Ape-X: 3): each transition's reward is the discounted sum of the next n
    rewards (fewer where the episode ends), its target bootstraps with gamma ** k from the state k
    steps on (`policy.nstep`, torchrl's MultiStepTransform, where transitions are made: the
    actors, `risnoma train`); 1: the paper's one-step TD target"""
    loss_function: Literal["l2", "smooth_l1", "l1"] = "smooth_l1"
    """distance between the chosen joint Q and its target"""
    branch_loss: Literal["joint", "bdq"] = "joint"
    """what the TD loss regresses on the target y = r + gamma^k V': "joint" the joint Q, the sum of the
    ten branches' chosen values (torchrl's `DQNLoss` on `MultiOneHot`); "bdq" each branch on its
    own, BDQ's loss (Tavakoli et al. 2018): mean_d distance(D q_d(s, a_d), y), where D q_d =
    V + D A_d is BDQ's branch Q and y bootstraps with their mean (the same V' as "joint"). The
    priorities stay |y - joint Q| either way"""
    grad_clip: float = 10.0
    """clip the gradient's global norm to this (0 disables)"""
    target_update: Literal["soft", "hard"] = "soft"
    """target network update: Polyak averaging (soft) or a periodic copy (hard)"""
    tau: float = 0.01
    """soft update rate: target <- (1 - tau) target + tau online, every update"""
    hard_interval: int = 500
    """hard update: copy the online network every this many updates"""
    greedy_net: Literal["target", "online"] = "target"
    """the network the greedy policy acts with (evaluations, snapshots, checkpoints' policy): the
    target (with soft updates a Polyak average of the online one over ~1/tau updates; the two compared
    in bench/results/greedy_net.txt), or the online one. Actors explore with the online one."""

    demo_weight: float = 1.0
    """weight of DQfD's large-margin loss (Hester et al. 2018) on the batch's demonstrations
    (transitions flagged `demo`: the actors' `demo_envs`, `risnoma train --demo-envs`); 0: off,
    demonstrations are then plain transitions"""
    demo_margin: float = 0.8
    """DQfD's margin: per branch, each choice other than the demonstrator's must score at least this
    much below it (the paper's 0.8)"""
    demo_priority: float = 0.0
    """DQfD's demonstration priority bonus (epsilon_d - epsilon_a): added to every demonstration's
    priority, its initial one (the actors') and each written back after an update, so the replay
    samples demonstrations more often than their TD errors alone would; 0: off"""

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in fields(self):  # every Literal field, whether it came from a flag, a file or code
            choices = typing.get_args(hints[f.name]) if typing.get_origin(hints[f.name]) is Literal else ()
            if choices and getattr(self, f.name) not in choices:
                raise ValueError(
                    f"{f.name} must be one of {', '.join(map(repr, choices))}; got {getattr(self, f.name)!r}"
                )
        if not 0.0 < self.gamma < 1.0:
            raise ValueError(f"gamma must lie in (0, 1), got {self.gamma}")
        for name in ("demo_weight", "demo_margin", "demo_priority", "cell_embedding", "allocation_reward"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.lr_decay_updates < 0:
            raise ValueError(f"lr_decay_updates must be >= 0, got {self.lr_decay_updates}")
        if not 0.0 < self.lr_final <= 1.0:
            raise ValueError(f"lr_final must lie in (0, 1], got {self.lr_final}")
        if not 1 <= self.n_steps <= MAX_STEPS:
            raise ValueError(f"n_steps must lie in [1, {MAX_STEPS}], got {self.n_steps}")
        if self.phase_alignment and not self.moves_first:
            raise ValueError("phase_alignment needs moves_first = true (it scores the phases at the chosen moves)")
        if self.allocation_reward > 0 and not self.moves_first:
            raise ValueError("allocation_reward needs moves_first = true (the phases' reward depends on the moves)")
        if self.strongest_alignment and not self.phase_alignment:
            raise ValueError("strongest_alignment needs phase_alignment = true (it adds to its alignment term)")
        if self.strongest_power and not self.moves_first:
            raise ValueError("strongest_power needs moves_first = true (the cells the moves enter)")
        if self.move_values and not self.moves_first:
            raise ValueError("move_values needs moves_first = true (the move heads of their own)")
        if self.resolve_moves and not self.moves_first:
            raise ValueError("resolve_moves needs moves_first = true (the moves are chosen before the allocation)")
        if not self.hidden:
            raise ValueError("hidden must name at least one trunk layer")
        if any(c < 1 for c in self.conv_channels):
            raise ValueError(f"conv_channels must be positive, got {list(self.conv_channels)}")

    def check_room(self, observation: str) -> None:
        """Refuse a room whose observation (`[room] observation`) this network cannot read: one
        ValueError naming both keys (`risnoma up`'s check of the file, `risnoma train`)."""
        if self.phase_alignment and observation not in ("channel", "plan"):
            raise ValueError(
                'learner.phase_alignment needs room.observation = "channel" or "plan" (its aligning phases), '
                f"got {observation!r}"
            )
        if self.strongest_power and observation not in ("channel", "plan"):
            raise ValueError(
                'learner.strongest_power needs room.observation = "channel" or "plan" (its capacities), '
                f"got {observation!r}"
            )
        if self.move_values and observation != "plan":
            raise ValueError(
                f'learner.move_values needs room.observation = "plan" (its move values), got {observation!r}'
            )

    @property
    def dueling(self) -> bool:
        """Whether the network has a state-value head and per-branch advantage heads."""
        return ALGOS[self.algo][0]

    @property
    def double(self) -> bool:
        """Whether the target takes the online network's argmax (double DQN)."""
        return ALGOS[self.algo][1]
