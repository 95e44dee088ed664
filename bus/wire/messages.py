"""The message types that cross between processes: named, versioned, never pickled.

Binary messages (:class:`TransitionBatch`, :class:`SampleBatch`, :class:`PriorityUpdate`,
:class:`Weights`) travel as safetensors bytes whose metadata carries the schema, version and
scalar fields; control messages (:class:`Demand`, :class:`Endpoints`, :class:`Metrics`) travel as
JSON objects with ``schema`` and ``version`` fields. See ``bus.wire.codec`` for the wire format.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, ClassVar

if TYPE_CHECKING:  # annotations only: the recorder and other byte-only tools load this without torch
    from tensordict import TensorDictBase
    from torch import Tensor

MetricValue = float | int | str | bool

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
        data: TensorDict [B] with exactly the keys of `bus.wire.transition.TRANSITION_FIELDS`
            (torchrl's names: "observation", "action", ("next", "reward"), ..., "priority").
        actor_id: the actor that produced them.
        seq: the actor's batch number: its start time in microseconds plus its batch counter, so
            a restarted actor's batches never take an earlier one's numbers (the replay keeps
            (actor_id, seq) to drop re-sent duplicates; gaps show batches never received).
    """

    SCHEMA: ClassVar[str] = "risnoma.TransitionBatch"
    VERSION: ClassVar[int] = 5  # 3: the "demo" flag; 4: "steps_to_next_obs" (n-step returns); 5: "next.original_reward"

    data: TensorDictBase
    actor_id: str
    seq: int

    def __len__(self) -> int:
        return int(self.data.batch_size[0]) if self.data.batch_dims else 0


@dataclasses.dataclass
class SampleBatch:
    """A batch sampled by the replay for one learner.

    Attributes:
        batch: the transitions (its ``actor_id`` is the replay's id, ``seq`` its counter), with
            their current priorities under "priority".
        index: [B] int64 item keys (insertion numbers, >= 0), to send back with new priorities.
        priority_weight: [B] float32 importance-sampling weights, finite and >= 0 (the key
            `DQNLoss` reads them under).
        learner_id: the learner it is for.
        seq: the replay's batch counter for that learner.
    """

    SCHEMA: ClassVar[str] = "risnoma.SampleBatch"
    VERSION: ClassVar[int] = (
        5  # 3: the transitions' "demo" flag; 4: their "steps_to_next_obs"; 5: "next.original_reward"
    )

    batch: TransitionBatch
    index: Tensor
    priority_weight: Tensor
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
    report: dict[str, Any] = dataclasses.field(default_factory=dict)  # JSON, as json.loads gives it


@dataclasses.dataclass
class Metrics:
    """Counters, rates and statistics of one process at one time (Unix seconds)."""

    SCHEMA: ClassVar[str] = "risnoma.Metrics"
    VERSION: ClassVar[int] = 1

    role: str
    ident: str
    time: float
    values: dict[str, MetricValue] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class Ack:
    """What the replay holds durably: per actor, the last few inclusive ranges [lo, hi] of the batch
    `seq`s it has on disk (`replay.held`); and those it received and refused (they failed its
    checks: re-sending them would not help). Repeated, so the latest message says everything; an
    actor forgets every batch either covers and re-sends the others to a restarted replay."""

    SCHEMA: ClassVar[str] = "risnoma.Ack"
    VERSION: ClassVar[int] = 1

    replay_id: str
    acked: dict[str, list[list[int]]] = dataclasses.field(default_factory=dict)
    refused: dict[str, list[list[int]]] = dataclasses.field(default_factory=dict)


Message = TransitionBatch | SampleBatch | PriorityUpdate | Weights | Demand | Endpoints | Metrics | Ack
BINARY_TYPES: tuple[type[Message], ...] = (TransitionBatch, SampleBatch, PriorityUpdate, Weights)
JSON_TYPES: tuple[type[Message], ...] = (Demand, Endpoints, Metrics, Ack)
MESSAGE_TYPES: dict[str, type[Message]] = {cls.SCHEMA: cls for cls in BINARY_TYPES + JSON_TYPES}
