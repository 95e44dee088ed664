"""Checks applied to every message before it is trusted (on decode) or sent (on encode).

Each check raises :class:`Invalid` with a one-line reason; ``bus.codec`` adds where the bytes
came from and turns it into ``BusDecodeError``.
"""
from __future__ import annotations

import functools
import math
from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

from tensordict import TensorDictBase

from risnoma.bus.messages import Ack, Demand, Endpoints, Metrics, PriorityUpdate, RunDims, SampleBatch, TransitionBatch, Weights
from risnoma.bus.transition import FIELDS_BY_NAME, TRANSITION_FIELDS
from risnoma.bus.wire import Invalid  # defined torch-free (bus.wire reads envelopes without torch)


def _dtype(name: str, t: Tensor, want: torch.dtype) -> None:
    if not isinstance(t, Tensor):
        raise Invalid(f"{name} is {type(t).__name__}, not a tensor")
    if t.dtype != want:
        raise Invalid(f"{name} has dtype {t.dtype}, expected {want}")


def _shape(name: str, t: Tensor, want: tuple[int | None, ...]) -> None:
    got = tuple(t.shape)
    if len(got) != len(want) or any(w is not None and g != w for g, w in zip(got, want)):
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
        member[start:start + n, d] = 1.0
        start += n
    return member


_TRANSITION_NAMES = frozenset(FIELDS_BY_NAME)


def _wire_name(key: object) -> str:
    return ".".join(key) if isinstance(key, tuple) else str(key)


def _ident(name: str, value: object) -> None:
    if not isinstance(value, str) or not value or len(value) > 200:
        raise Invalid(f"{name} must be a non-empty string of at most 200 characters, got {value!r}")


def _count(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise Invalid(f"{name} must be an integer >= 0, got {value!r}")


def check_transition_tensors(t: Mapping[str, Tensor], dims: RunDims | None, where: str = "") -> int:
    """Check a transition batch's tensors by wire name ("next.reward") against the one
    declaration (`bus.transition`): exactly its keys, their dtypes, shapes (against each other and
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
    known = {"obs_dim": dims.obs_dim if dims else (int(obs.shape[1]) if obs.dim() == 2 else None),
             "mask_dim": dims.mask_dim if dims else (int(mask.shape[1]) if mask.dim() == 2 else None)}
    for f in TRANSITION_FIELDS:
        x = t[f.name]
        _dtype(where + f.name, x, f.dtype)
        _shape(where + f.name, x, (batch, *(d if isinstance(d, int) else known[d] for d in f.shape)))
        if f.finite:
            _finite(where + f.name, x)
    priority = _np(t["priority"])
    if not (priority > 0).all():
        raise Invalid(f"{where}priority must be > 0 (min {priority.min():g})")
    if (_np(t["next.terminated"]) > _np(t["next.done"])).any():
        raise Invalid(f"{where}next.terminated is set where next.done is not")
    if dims is not None:
        counts = _np(t["action"]).astype(np.float32) @ _membership(dims.nvec)
        bad = counts != 1
        if bad.any():
            row, branch = (int(i) for i in np.argwhere(bad)[0])
            raise Invalid(f"{where}action[{row}] has {int(round(counts[row, branch]))} choices in branch {branch} "
                          f"(of size {dims.nvec[branch]}); exactly one per branch")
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
    _ident(where + "actor_id", actor_id)
    _count(where + "seq", seq)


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
    _ident("learner_id", sb.learner_id)
    _count("seq", sb.seq)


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
    _ident("learner_id", pu.learner_id)


def check_weights(w: Weights, reference: Mapping[str, Tensor] | None = None) -> None:
    """Check a Weights message: finite floats; names, shapes and dtypes if a reference is given."""
    _count("version", w.version)
    _ident("learner_id", w.learner_id)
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
            raise Invalid(f"state names differ from the model: missing {sorted(missing)[:5]}, "
                          f"unexpected {sorted(extra)[:5]}")
        for name, ref in reference.items():
            got = w.state[name]
            if tuple(got.shape) != tuple(ref.shape) or got.dtype != ref.dtype:
                raise Invalid(f"state[{name!r}] is {got.dtype}{list(got.shape)}, "
                              f"the model has {ref.dtype}{list(ref.shape)}")


def _number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise Invalid(f"{name} must be a finite number, got {value!r}")
    return float(value)


def check_demand(d: Demand) -> None:
    """Check a Demand: a learner id and credits >= 0."""
    _ident("learner_id", d.learner_id)
    _count("credits", d.credits)


def check_ack(a: Ack) -> None:
    """Check an Ack: a replay id, and at most 4096 actor ids each with at most 64 ranges [lo, hi]
    of seqs, 0 <= lo <= hi."""
    _ident("replay_id", a.replay_id)
    for name, table in (("acked", a.acked), ("refused", a.refused)):
        if not isinstance(table, dict) or len(table) > 4096:
            raise Invalid(f"{name} must be an object of at most 4096 actor ids")
        for actor_id, ranges in table.items():
            _ident(f"{name} actor id", actor_id)
            if not isinstance(ranges, list) or len(ranges) > 64:
                raise Invalid(f"{name}[{actor_id!r}] must be a list of at most 64 ranges")
            for r in ranges:
                if not isinstance(r, list) or len(r) != 2:
                    raise Invalid(f"{name}[{actor_id!r}]: a range must be [lo, hi], got {r!r}")
                _count(f"{name}[{actor_id!r}] lo", r[0])
                _count(f"{name}[{actor_id!r}] hi", r[1])
                if r[0] > r[1]:
                    raise Invalid(f"{name}[{actor_id!r}]: range {r} has lo > hi")


def check_endpoints(e: Endpoints) -> None:
    """Check Endpoints: S >= 1 sets of the same X >= 1 robots, each [x0, y0, x1, y1] finite."""
    if not isinstance(e.sets, list) or not e.sets:
        raise Invalid("sets must be a non-empty list")
    robots: int | None = None
    for s, one in enumerate(e.sets):
        if not isinstance(one, list) or not one:
            raise Invalid(f"sets[{s}] must be a non-empty list of robots")
        if robots is not None and len(one) != robots:
            raise Invalid(f"sets[{s}] has {len(one)} robots, sets[0] has {robots}")
        robots = len(one)
        for r, coords in enumerate(one):
            if not isinstance(coords, list) or len(coords) != 4:
                raise Invalid(f"sets[{s}][{r}] must be [x0, y0, x1, y1]")
            for c in coords:
                _number(f"sets[{s}][{r}]", c)
    if not isinstance(e.report, dict):
        raise Invalid(f"report must be an object, got {type(e.report).__name__}")
    _finite_json("report", e.report)


def _finite_json(where: str, value: object, depth: int = 0) -> None:
    """Every number inside a JSON value is finite (json reads 1e400 as inf); nesting is bounded."""
    if depth > 32:
        raise Invalid(f"{where}: nested more than 32 levels")
    if isinstance(value, dict):
        for key, item in value.items():
            _finite_json(f"{where}.{key}", item, depth + 1)
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _finite_json(f"{where}[{i}]", item, depth + 1)
    elif isinstance(value, float) and not math.isfinite(value):
        raise Invalid(f"{where} is {value}, not a finite number")


def check_metrics(m: Metrics) -> None:
    """Check Metrics: role, id, a finite time and values that are finite numbers, bools or strings."""
    _ident("role", m.role)
    _ident("ident", m.ident)
    _number("time", m.time)
    if not isinstance(m.values, dict):
        raise Invalid(f"values must be an object, got {type(m.values).__name__}")
    for key, value in m.values.items():
        if not isinstance(key, str) or not key:
            raise Invalid(f"metric name {key!r} must be a non-empty string")
        if not isinstance(value, (str, bool)):
            _number(f"values[{key!r}]", value)
