"""The message types that cross between processes: named, versioned, never pickled.

Binary messages (:class:`TransitionBatch`, :class:`SampleBatch`, :class:`PriorityUpdate`,
:class:`Weights`) travel as safetensors bytes whose metadata carries the schema, version and
scalar fields; control messages (:class:`Demand`, :class:`Endpoints`, :class:`Metrics`) travel as
JSON objects with ``schema`` and ``version`` fields. See ``bus.codec`` for the wire format.
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar, Union

import torch
from torch import Tensor

MetricValue = Union[float, int, str, bool]

DEFAULT_OBS_DIM = 23
DEFAULT_NVEC: tuple[int, ...] = (8, 8, 8, 8, 5, 5, 5, 4, 4, 4)


@dataclasses.dataclass(frozen=True)
class RunDims:
    """The dimensions of a run, against which decoded tensors are checked.

    Attributes:
        obs_dim: length of one observation vector.
        nvec: the number of choices of each action branch (room.md section 7).
    """

    obs_dim: int = DEFAULT_OBS_DIM
    nvec: tuple[int, ...] = DEFAULT_NVEC

    def __post_init__(self) -> None:
        if self.obs_dim <= 0 or not self.nvec or min(self.nvec) <= 0:
            raise ValueError(f"bad run dimensions obs_dim={self.obs_dim} nvec={self.nvec}")
        object.__setattr__(self, "nvec", tuple(int(n) for n in self.nvec))

    @property
    def n_branches(self) -> int:
        """Number of action branches."""
        return len(self.nvec)

    @property
    def mask_dim(self) -> int:
        """Length of the flat action mask (one entry per choice of every branch)."""
        return sum(self.nvec)


@dataclasses.dataclass
class TransitionBatch:
    """B transitions from one actor, with their initial priorities.

    Attributes:
        obs: [B, obs_dim] float32 observations.
        action: [B, n_branches] int64 chosen index of each branch.
        reward: [B] float32.
        next_obs: [B, obs_dim] float32.
        done: [B] bool, the episode ended (terminated or truncated).
        terminated: [B] bool, a true terminal state: no bootstrapping. Implies ``done``.
        next_mask: [B, mask_dim] bool, valid choices in ``next_obs`` (branches concatenated).
        priority: [B] float32 initial priorities, > 0.
        weights_version: [B] int64 version of the weights that chose each action.
        actor_id: the actor that produced them.
        seq: the actor's batch counter (gaps show losses).
    """

    SCHEMA: ClassVar[str] = "risnoma.TransitionBatch"
    VERSION: ClassVar[int] = 1
    TENSORS: ClassVar[tuple[str, ...]] = (
        "obs", "action", "reward", "next_obs", "done", "terminated", "next_mask", "priority", "weights_version")

    obs: Tensor
    action: Tensor
    reward: Tensor
    next_obs: Tensor
    done: Tensor
    terminated: Tensor
    next_mask: Tensor
    priority: Tensor
    weights_version: Tensor
    actor_id: str
    seq: int

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    def tensors(self) -> dict[str, Tensor]:
        """The tensor fields by name."""
        return {name: getattr(self, name) for name in self.TENSORS}


@dataclasses.dataclass
class SampleBatch:
    """A batch sampled by the replay for one learner.

    Attributes:
        batch: the transitions (its ``actor_id`` is the replay's id, ``seq`` its counter).
        index: [B] int64 buffer indices, >= 0, to send back with new priorities.
        weight: [B] float32 importance-sampling weights, finite and >= 0.
        learner_id: the learner it is for.
        seq: the replay's batch counter for that learner.
    """

    SCHEMA: ClassVar[str] = "risnoma.SampleBatch"
    VERSION: ClassVar[int] = 1

    batch: TransitionBatch
    index: Tensor
    weight: Tensor
    learner_id: str
    seq: int

    def __len__(self) -> int:
        return len(self.batch)


@dataclasses.dataclass
class PriorityUpdate:
    """New priorities for buffer entries, from a learner.

    Attributes:
        index: [B] int64 buffer indices, >= 0.
        priority: [B] float32 priorities, finite and > 0.
        learner_id: the learner that computed them.
    """

    SCHEMA: ClassVar[str] = "risnoma.PriorityUpdate"
    VERSION: ClassVar[int] = 1

    index: Tensor
    priority: Tensor
    learner_id: str


@dataclasses.dataclass
class Weights:
    """A versioned Q-network ``state_dict`` (floating tensors must be finite).

    Attributes:
        version: monotonically increasing weights version (>= 0).
        state: parameter and buffer tensors by name.
        learner_id: the learner that published them.
    """

    SCHEMA: ClassVar[str] = "risnoma.Weights"
    VERSION: ClassVar[int] = 1

    version: int
    state: dict[str, Tensor]
    learner_id: str


@dataclasses.dataclass
class Demand:
    """How many more batches a learner can take right now (credits, >= 0; 0 withdraws what is left)."""

    SCHEMA: ClassVar[str] = "risnoma.Demand"
    VERSION: ClassVar[int] = 1

    learner_id: str
    credits: int


@dataclasses.dataclass
class Endpoints:
    """Candidate endpoint sets and the predictor's report.

    Attributes:
        sets: S sets x X robots x ``[x0, y0, x1, y1]`` in metres (start and end of each robot).
        report: free-form JSON object (model errors, horizon, ...).
    """

    SCHEMA: ClassVar[str] = "risnoma.Endpoints"
    VERSION: ClassVar[int] = 1

    sets: list[list[list[float]]]
    report: dict[str, object] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class Metrics:
    """Counters, rates and statistics of one process at one time (Unix seconds)."""

    SCHEMA: ClassVar[str] = "risnoma.Metrics"
    VERSION: ClassVar[int] = 1

    role: str
    ident: str
    time: float
    values: dict[str, MetricValue] = dataclasses.field(default_factory=dict)


BINARY_TYPES: tuple[type, ...] = (TransitionBatch, SampleBatch, PriorityUpdate, Weights)
JSON_TYPES: tuple[type, ...] = (Demand, Endpoints, Metrics)
MESSAGE_TYPES: dict[str, type] = {cls.SCHEMA: cls for cls in BINARY_TYPES + JSON_TYPES}
Message = Union[TransitionBatch, SampleBatch, PriorityUpdate, Weights, Demand, Endpoints, Metrics]

# Tensor dtypes of a TransitionBatch (and of the same fields inside a SampleBatch).
TRANSITION_DTYPES: dict[str, torch.dtype] = {
    "obs": torch.float32, "action": torch.int64, "reward": torch.float32, "next_obs": torch.float32,
    "done": torch.bool, "terminated": torch.bool, "next_mask": torch.bool, "priority": torch.float32,
    "weights_version": torch.int64,
}
