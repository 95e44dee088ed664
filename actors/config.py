"""The actor's settings (the `[actor]` table), apart from the actor's process so that `risnoma up`
can check a configuration file before it starts anything, without importing torch."""

from __future__ import annotations

import dataclasses
from typing import Annotated

import tyro

from risnoma.policy.config import DEMO_ALLOCATIONS, EXPLORE_MODES, DemoAllocation, ExploreMode, check_choice


@dataclasses.dataclass
class ActorConfig:
    """Settings of one actor process (the `[actor]` table of the system config)."""

    envs: int = 16
    """rooms stepped together by this actor (one batched RoomEnv)"""
    max_actors: int = 8
    """the most actors the run is planned for, M: the Ape-X schedule spreads over M ids, so an actor's
    epsilon depends on its id only and adding actors changes no other actor's"""
    epsilon: float = 0.4
    """Ape-X base exploration rate: actor i explores with epsilon ** (1 + alpha_eps * min(i, M - 1) / (M - 1))"""
    alpha_eps: float = 7.0
    """Ape-X epsilon exponent spread (alpha)"""
    explore: ExploreMode = "joint"
    """epsilon-greedy over the whole joint action (joint) or over each branch on its own (branch)"""
    uniform_share: float = 0.0
    """once the predictor's candidate sets arrived, the share of episodes that still draw uniform
    endpoints (a mix, so that the policy also meets sets the predictor never proposed)"""
    demo_envs: int = 0
    """rooms beside `envs` that the rate-aware planner steps (quick phase search), their transitions
    flagged `demo` (demonstrations, for the learner's DQfD margin loss: `[learner] demo_weight`);
    0: none. They draw endpoints as the other rooms do and are left out of the actor's sum-rate"""
    demo_allocation: DemoAllocation = "search"
    """how the demonstrating planner picks each step's phases and powers: "search" the allocator's
    best (coordinate ascent); "strongest" the phases aligned for the robot entering the most capacity
    and the best powers for them (`RateAwarePolicy`): one consistent answer to imitate where the
    search's optimum is flat"""
    batch: int = 256
    """transitions per published TransitionBatch"""
    gamma: Annotated[
        float | None, tyro.conf.arg(help_behavior_hint="(default: the [learner] table's gamma, 0.9 unless set)")
    ] = None
    """discount for the initial priorities"""
    weights_timeout_s: float = 30.0
    """how long to wait for the first weights before acting (0: start with random weights at once)"""
    id_wait_s: float = 10.0
    """with --id, how long the id may stay held by another live actor before this one gives up
    (exit 2): a crashed predecessor's claim lingers until its session's lease runs out"""
    max_version_jump: int = 100_000
    """weights more than this many versions ahead of the ones held are refused (a forged version
    of 1e9 would otherwise freeze the actor on it: every real one after it looks old)"""
    endpoints_timeout_s: float = 1.0
    """how long the start-up query for the predictor's endpoints waits"""
    metrics_every_s: float = 1.0
    """seconds between metrics messages"""
    seed: int = 0
    """random seed (the actor's id is added, so actors differ)"""
    max_steps: int = 0
    """stop after this many steps of the batched env (each yields `envs` transitions); 0: until stopped"""
    sync_every_steps: int = 10
    """poll the weights and endpoints subscriptions every this many env steps"""
    linger_s: float = 0.5
    """wait this long after the last publish before closing the session (closing drops queued messages)"""
    outbox_batches: int = 256
    """batches kept until the replay acknowledges them (re-sent to a restarted replay); when that
    many wait, the actor waits too (backpressure, never a drop)"""
    ack_wait_s: float = 5.0
    """at stop, wait this long for the replay to acknowledge what is still in the outbox"""
    resend_after_s: float = 5.0
    """send a batch again when the replay has not acknowledged it this long after (it acknowledges
    within a fraction of a second: the batch was lost on the way, e.g. while a replay restarted)"""
    device: str = "cpu"
    """where the rooms and the network run: cpu, cuda, cuda:N or auto (CUDA when present); not a GPU
    unless asked: 16 rooms are too few to fill one, and actors on one host would share it"""

    def __post_init__(self) -> None:
        if not 0.0 <= self.uniform_share <= 1.0:
            raise ValueError(f"uniform_share must lie in [0, 1], got {self.uniform_share}")
        if self.explore not in EXPLORE_MODES:
            raise ValueError(f"explore must be one of {', '.join(map(repr, EXPLORE_MODES))}; got {self.explore!r}")
        if self.demo_envs < 0:
            raise ValueError(f"demo_envs must be >= 0, got {self.demo_envs}")
        check_choice("demo_allocation", self.demo_allocation, DEMO_ALLOCATIONS)
        if min(self.envs, self.batch, self.max_actors, self.sync_every_steps, self.outbox_batches) < 1:
            raise ValueError("envs, batch, max_actors, sync_every_steps and outbox_batches must be >= 1")
        if self.gamma is not None and not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must lie in [0, 1), got {self.gamma}")
        if self.max_steps < 0 or self.weights_timeout_s < 0 or self.id_wait_s < 0 or self.metrics_every_s <= 0:
            raise ValueError("need max_steps >= 0, weights_timeout_s >= 0, id_wait_s >= 0, metrics_every_s > 0")
