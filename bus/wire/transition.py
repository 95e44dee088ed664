"""One transition, declared once: its torchrl keys, dtypes and shapes, from the env to `DQNLoss`.

A transition is a TensorDict row with exactly the keys the room env and the policy write and
torchrl's `DQNLoss` reads, under the same names everywhere: in the actor's TensorDict, on the wire
(safetensors, nested keys joined with "."), in the replay's storage, in the sample batch and in
the loss. Nothing renames a field on the way, and every reader (validation, the replay's
checkpoint, the MCAP schema description, the single-process trainer's buffer) reads this table.

    key                       dtype    shape (after the batch dim)   written by
    observation               float32  [obs_dim]                     env
    action_mask               bool     [mask_dim]                    env (allowed choices at s)
    action                    bool     [mask_dim]                    policy: multi one-hot, one per branch
    next.observation          float32  [obs_dim]                     env
    next.action_mask          bool     [mask_dim]                    env
    next.reward               float32  [1]                           env
    next.done                 bool     [1]                           env
    next.terminated           bool     [1]                           env (no bootstrap)
    priority                  float32  []                            actor: initial priority (> 0)
    weights_version           int64    []                            actor: weights that chose the action
    demo                      bool     []                            actor: chosen by the planner (a demonstration)
    steps_to_next_obs         int64    []                            actor: k, the steps the return spans (n-step)
    next.original_reward      float32  [1]                           actor: r_t, the first step's own reward (n-step)

With n-step returns (`[learner] n_steps` = n > 1) a transition spans k <= n env steps (k < n where
the episode ended inside the window): next.reward is the discounted sum of their k rewards,
next.* the state after the k-th step, and the target bootstraps with gamma ** k
(`policy.nstep`, torchrl's `MultiStepTransform`; its key names the field), and
next.original_reward keeps the first step's reward alone (torchrl's name for it; what the phase and
power heads can regress on, `[learner] allocation_reward`). With n = 1, k = 1 and it is next.reward.

`STEP_KEYS` are the first eight (what one env step gives); `TRANSITION_KEYS` add the five the
actor computes. The action travels as bool: the env's
`MultiOneHot` spec is int64, eight times the bytes for the same bits (`DQNLoss` casts it to float).
A test holds this table against `RoomEnv`'s specs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # torch and tensordict load when a function runs: the declaration alone needs neither
    import torch
    from tensordict import TensorDict, TensorDictBase

    from risnoma.bus.wire.messages import RunDims

NestedKey = str | tuple[str, ...]


@dataclass(frozen=True)
class Field:
    """One key of a transition: its dtype, its shape after the batch dimension (names of run
    dimensions or numbers), and whether its values must be finite."""

    key: NestedKey
    dtype_name: str  # a torch dtype's name: "float32", "bool", "int64"
    shape: tuple[str | int, ...]
    finite: bool = False
    name: str = ""  # the key as one string ("next.reward"): its name on the wire and in checkpoints

    def __post_init__(self) -> None:
        object.__setattr__(self, "name", ".".join(self.key) if isinstance(self.key, tuple) else self.key)

    @property
    def dtype(self) -> torch.dtype:
        import torch

        return getattr(torch, self.dtype_name)

    def trailing(self, dims: RunDims | None) -> tuple[int | None, ...]:
        """The shape after the batch dimension for `dims` (None where dims are not known)."""
        sizes = {"obs_dim": dims.obs_dim, "mask_dim": dims.mask_dim} if dims is not None else {}
        return tuple(d if isinstance(d, int) else sizes.get(d) for d in self.shape)


STEP_FIELDS: tuple[Field, ...] = (
    Field("observation", "float32", ("obs_dim",), finite=True),
    Field("action_mask", "bool", ("mask_dim",)),
    Field("action", "bool", ("mask_dim",)),
    Field(("next", "observation"), "float32", ("obs_dim",), finite=True),
    Field(("next", "action_mask"), "bool", ("mask_dim",)),
    Field(("next", "reward"), "float32", (1,), finite=True),
    Field(("next", "done"), "bool", (1,)),
    Field(("next", "terminated"), "bool", (1,)),
)
TRANSITION_FIELDS: tuple[Field, ...] = STEP_FIELDS + (
    Field("priority", "float32", (), finite=True),
    Field("weights_version", "int64", ()),
    Field("demo", "bool", ()),
    Field("steps_to_next_obs", "int64", ()),
    Field(("next", "original_reward"), "float32", (1,), finite=True),
)
STEP_REWARD_KEY = ("next", "original_reward")  # r_t of an n-step transition (torchrl's MultiStepTransform's name)
STEPS_KEY = "steps_to_next_obs"  # k of an n-step transition (torchrl's MultiStepTransform writes this key)
MAX_STEPS = 64  # the longest n-step window a transition may span (validation; `[learner] n_steps`)
DEMO_KEY = (
    "demo"  # True where the rate-aware planner chose the action (`[actor] demo_envs`): DQfD's margin loss reads it
)
PRIORITY_KEY = "priority"  # what prioritized buffers read and the loss writes back (|TD error|)
STEP_KEYS: tuple[NestedKey, ...] = tuple(f.key for f in STEP_FIELDS)
TRANSITION_KEYS: tuple[NestedKey, ...] = tuple(f.key for f in TRANSITION_FIELDS)
FIELDS_BY_NAME: dict[str, Field] = {f.name: f for f in TRANSITION_FIELDS}


def as_transitions(td: TensorDictBase, fields: tuple[Field, ...] = TRANSITION_FIELDS) -> TensorDict:
    """`td`'s transition keys only, each in its declared dtype, as a flat batch [B] (a KeyError
    names a missing key)."""
    from tensordict import TensorDict

    out = TensorDict({}, batch_size=td.batch_size)
    for f in fields:
        out.set(f.key, td.get(f.key).to(f.dtype))
    return out


def to_flat(td: TensorDictBase) -> dict[str, torch.Tensor]:
    """Tensors by wire name ("next.reward"), in declaration order."""
    return {f.name: td.get(f.key) for f in TRANSITION_FIELDS}


def from_flat(tensors: dict[str, torch.Tensor], batch: int) -> TensorDict:
    """The inverse of `to_flat` for `batch` rows (validated tensors: `bus.wire.validate`): the keys
    nested ("next.reward" -> ("next", "reward")) in one TensorDict built at once."""
    from tensordict import TensorDict

    nested: dict[str, Any] = {}
    for name, t in tensors.items():
        key = FIELDS_BY_NAME[name].key if name in FIELDS_BY_NAME else name
        if isinstance(key, tuple):
            nested.setdefault(key[0], {})[key[1]] = t
        else:
            nested[key] = t
    return TensorDict(nested, batch_size=[batch])


__all__ = [
    "PRIORITY_KEY",
    "DEMO_KEY",
    "STEPS_KEY",
    "STEP_REWARD_KEY",
    "MAX_STEPS",
    "Field",
    "STEP_FIELDS",
    "TRANSITION_FIELDS",
    "STEP_KEYS",
    "TRANSITION_KEYS",
    "FIELDS_BY_NAME",
    "as_transitions",
    "to_flat",
    "from_flat",
]
