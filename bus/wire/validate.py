"""Checks applied to every message before it is trusted (on decode) or sent (on encode).

Each check raises :class:`Invalid` with a one-line reason; ``bus.wire.codec`` adds where the bytes
came from and turns it into ``BusDecodeError``. The JSON control messages' checks need no torch and
live in ``bus.wire.control``.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor

from risnoma.bus.wire.control import check_count, check_ident
from risnoma.bus.wire.envelope import (
    Invalid as Invalid,  # re-exported; defined torch-free (bus.wire.envelope reads envelopes)
)
from risnoma.bus.wire.messages import PriorityUpdate, RunDims, SampleBatch, TransitionBatch, Weights
from risnoma.bus.wire.transition import FIELDS_BY_NAME, MAX_STEPS, STEPS_KEY, TRANSITION_FIELDS


def _dtype(name: str, t: Tensor, want: torch.dtype) -> None:
    if not isinstance(t, Tensor):
        raise Invalid(f"{name} is {type(t).__name__}, not a tensor")
    if t.dtype != want:
        raise Invalid(f"{name} has dtype {t.dtype}, expected {want}")


def _shape(name: str, t: Tensor, want: tuple[int | None, ...]) -> None:
    got = tuple(t.shape)
    if len(got) != len(want) or any(w is not None and g != w for g, w in zip(got, want, strict=True)):
        shown = "x".join("?" if w is None else str(w) for w in want)
        raise Invalid(f"{name} has shape {list(got)}, expected [{shown}]")


# numpy on the tensors' memory (zero-copy) costs a few us per check; small torch ops cost ~10 us.
def _np(t: Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def _finite(name: str, t: Tensor) -> None:
    if t.dtype in (torch.bfloat16, torch.float16):
        ok = bool(torch.isfinite(t).all())
    else:
        ok = bool(np.isfinite(_np(t)).all())
    if not ok:
        raise Invalid(f"{name} holds NaN or infinite values")


@functools.lru_cache(maxsize=16)
def _membership(nvec: tuple[int, ...]) -> np.ndarray:
    """[sum(nvec), D] float32: entry j belongs to branch d (a flat action times it counts choices per branch)."""
    member = np.zeros((sum(nvec), len(nvec)), dtype=np.float32)
    start = 0
    for d, n in enumerate(nvec):
        member[start : start + n, d] = 1.0
        start += n
    return member


_TRANSITION_NAMES = frozenset(FIELDS_BY_NAME)


def _wire_name(key: object) -> str:
    return ".".join(key) if isinstance(key, tuple) else str(key)


def check_transition_tensors(t: Mapping[str, Tensor], dims: RunDims | None, where: str = "") -> int:
    """Check a transition batch's tensors by wire name ("next.reward") against the one
    declaration (`bus.wire.transition`): exactly its keys, their dtypes, shapes (against each other and
    the run's dimensions) and finiteness; priorities > 0, terminated only where done, and exactly
    one choice per action branch. Returns B."""
    if set(t) != _TRANSITION_NAMES:
        missing, extra = sorted(_TRANSITION_NAMES - set(t)), sorted(set(t) - _TRANSITION_NAMES)
        raise Invalid(f"{where}transition keys missing {missing}" + (f", unexpected {extra}" if extra else ""))
    obs, mask = t["observation"], t["action_mask"]
    for name, x in (("observation", obs), ("action_mask", mask)):
        if not isinstance(x, Tensor):
            raise Invalid(f"{where}{name} is {type(x).__name__}, not a tensor")
    batch = int(obs.shape[0]) if obs.dim() >= 1 else 0
    if batch == 0:
        raise Invalid(f"{where}observation is empty or not a batch (shape {list(obs.shape)})")
    known = {
        "obs_dim": dims.obs_dim if dims else (int(obs.shape[1]) if obs.dim() == 2 else None),
        "mask_dim": dims.mask_dim if dims else (int(mask.shape[1]) if mask.dim() == 2 else None),
    }
    for f in TRANSITION_FIELDS:
        x = t[f.name]
        _dtype(where + f.name, x, f.dtype)
        _shape(where + f.name, x, (batch, *(d if isinstance(d, int) else known[d] for d in f.shape)))
        if f.finite:
            _finite(where + f.name, x)
    priority = _np(t["priority"])
    if not (priority > 0).all():
        raise Invalid(f"{where}priority must be > 0 (min {priority.min():g})")
    steps = _np(t[STEPS_KEY])
    if steps.size and not ((steps >= 1) & (steps <= MAX_STEPS)).all():
        raise Invalid(f"{where}{STEPS_KEY} must lie in [1, {MAX_STEPS}] (got {steps.min()}..{steps.max()})")
    if (_np(t["next.terminated"]) > _np(t["next.done"])).any():
        raise Invalid(f"{where}next.terminated is set where next.done is not")
    if dims is not None:
        counts = _np(t["action"]).astype(np.float32) @ _membership(dims.nvec)
        bad = counts != 1
        if bad.any():
            row, branch = (int(i) for i in np.argwhere(bad)[0])
            raise Invalid(
                f"{where}action[{row}] has {int(round(counts[row, branch]))} choices in branch {branch} "
                f"(of size {dims.nvec[branch]}); exactly one per branch"
            )
    return batch


def check_transitions(tb: TransitionBatch, dims: RunDims | None, where: str = "") -> int:
    """Check a TransitionBatch: its TensorDict holds exactly a transition's keys, which pass
    `check_transition_tensors`, and its actor id and seq are sound. Returns B."""
    td = tb.data
    if not isinstance(td, TensorDictBase):
        raise Invalid(f"{where}data is {type(td).__name__}, not a TensorDict")
    flat = {_wire_name(k): td.get(k) for k in td.keys(include_nested=True, leaves_only=True)}
    batch = check_transition_tensors(flat, dims, where)
    check_ident_seq(tb.actor_id, tb.seq, where)
    return batch


def check_ident_seq(actor_id: object, seq: object, where: str = "") -> None:
    """A batch's actor id (one plain string) and its sequence number (an integer >= 0)."""
    check_ident(where + "actor_id", actor_id)
    check_count(where + "seq", seq)


def check_sample(sb: SampleBatch, dims: RunDims | None) -> None:
    """Check a SampleBatch: its transitions, indices and importance weights."""
    check_sample_fields(sb, check_transitions(sb.batch, dims, "batch."))


def check_sample_fields(sb: SampleBatch, batch: int) -> None:
    """A SampleBatch's own fields for `batch` transitions: item keys, weights, learner id, seq."""
    _dtype("index", sb.index, torch.int64)
    _dtype("priority_weight", sb.priority_weight, torch.float32)
    _shape("index", sb.index, (batch,))
    _shape("priority_weight", sb.priority_weight, (batch,))
    if (_np(sb.index) < 0).any():
        raise Invalid("index holds a negative buffer index")
    _finite("priority_weight", sb.priority_weight)
    if (_np(sb.priority_weight) < 0).any():
        raise Invalid("priority_weight must be >= 0")
    check_ident("learner_id", sb.learner_id)
    check_count("seq", sb.seq)


def check_priorities(pu: PriorityUpdate) -> None:
    """Check a PriorityUpdate: matching [B] indices >= 0 and finite priorities > 0."""
    _dtype("index", pu.index, torch.int64)
    _dtype("priority", pu.priority, torch.float32)
    _shape("index", pu.index, (None,))
    _shape("priority", pu.priority, (pu.index.shape[0],))
    if bool((pu.index < 0).any()):
        raise Invalid("index holds a negative buffer index")
    _finite("priority", pu.priority)
    if bool((pu.priority <= 0).any()):
        raise Invalid("priority must be > 0")
    check_ident("learner_id", pu.learner_id)


def check_weights(w: Weights, reference: Mapping[str, Tensor] | None = None) -> None:
    """Check a Weights message: finite floats; names, shapes and dtypes if a reference is given."""
    check_count("version", w.version)
    check_ident("learner_id", w.learner_id)
    if not w.state:
        raise Invalid("state is empty")
    for name, t in w.state.items():
        if not isinstance(name, str) or not name or name == "__metadata__":
            raise Invalid(f"bad tensor name {name!r}")
        if not isinstance(t, Tensor):
            raise Invalid(f"state[{name!r}] is {type(t).__name__}, not a tensor")
        if t.is_floating_point():
            _finite(f"state[{name!r}]", t)
    if reference is not None:
        missing, extra = set(reference) - set(w.state), set(w.state) - set(reference)
        if missing or extra:
            raise Invalid(
                f"state names differ from the model: missing {sorted(missing)[:5]}, unexpected {sorted(extra)[:5]}"
            )
        for name, ref in reference.items():
            got = w.state[name]
            if tuple(got.shape) != tuple(ref.shape) or got.dtype != ref.dtype:
                raise Invalid(
                    f"state[{name!r}] is {got.dtype}{list(got.shape)}, the model has {ref.dtype}{list(ref.shape)}"
                )
