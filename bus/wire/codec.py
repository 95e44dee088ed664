"""Encode messages to bytes and decode bytes from the network without trusting them.

Binary messages are safetensors: an 8-byte header length, a JSON header (tensor dtypes, shapes,
offsets and a ``__metadata__`` string map holding ``schema``, ``version`` and scalar fields),
then raw tensor data. Control messages are UTF-8 JSON objects with ``schema`` and ``version``.
Nothing is pickled. :func:`decode` checks size, header, schema, version, keys, dtypes, shapes,
index ranges and finiteness, and raises :class:`BusDecodeError` on the first problem.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any, TypeVar, overload

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors  # bytes -> tensors; never a pickle
from torch import Tensor

from risnoma.bus.wire import validate as v
from risnoma.bus.wire.control import build_control, check_control, encode_control
from risnoma.bus.wire.envelope import DEFAULT_MAX_BYTES, _check_header, open_envelope
from risnoma.bus.wire.envelope import BusDecodeError as BusDecodeError  # re-exported: decode raises it
from risnoma.bus.wire.envelope import schema_of as schema_of  # re-exported
from risnoma.bus.wire.messages import (
    JSON_TYPES,
    Message,
    PriorityUpdate,
    RunDims,
    SampleBatch,
    TransitionBatch,
    Weights,
)
from risnoma.bus.wire.transition import FIELDS_BY_NAME, from_flat, to_flat

M = TypeVar("M", bound=Message)

_TRANSITION_NAMES = tuple(FIELDS_BY_NAME)
_TORCH_TO_ST = {
    torch.float64: "F64",
    torch.float32: "F32",
    torch.float16: "F16",
    torch.bfloat16: "BF16",
    torch.int64: "I64",
    torch.int32: "I32",
    torch.int16: "I16",
    torch.int8: "I8",
    torch.uint8: "U8",
    torch.bool: "BOOL",
}


def _st_save(tensors: dict[str, Tensor], metadata: dict[str, str]) -> bytes:
    """Write the safetensors format directly (one copy; ``safetensors.torch.save`` is 4x slower here).

    Views that share storage are fine: each tensor's bytes are copied out.
    """
    header: dict[str, object] = {"__metadata__": metadata}
    chunks: list[memoryview] = []
    offset = 0
    for name, t in tensors.items():
        if t.dtype not in _TORCH_TO_ST:
            raise ValueError(f"cannot encode tensor {name!r} of dtype {t.dtype}")
        flat = t.detach().cpu().contiguous().reshape(-1).view(torch.uint8)
        header[name] = {
            "dtype": _TORCH_TO_ST[t.dtype],
            "shape": list(t.shape),
            "data_offsets": [offset, offset + flat.numel()],
        }
        offset += flat.numel()
        chunks.append(flat.numpy().data)  # the array's buffer as a memoryview, no copy
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # safetensors pads the header to 8-byte alignment
    return b"".join([len(text).to_bytes(8, "little"), text, *chunks])


def _meta(msg: Message) -> dict[str, str]:
    return {"schema": msg.SCHEMA, "version": str(msg.VERSION)}


def encode(msg: Message, validate: bool = False) -> bytes:
    """Serialise a message.

    Args:
        msg: any bus message.
        validate: run the receiver's checks first (a ``ValueError`` names the problem). Off by
            default because every receiver validates; JSON messages always refuse NaN/inf.
    """
    if validate:
        try:
            _check(msg, None, None)
        except v.Invalid as exc:
            raise ValueError(f"cannot encode {type(msg).__name__}: {exc}") from None
    if isinstance(msg, JSON_TYPES):
        return encode_control(msg)
    meta = _meta(msg)
    if isinstance(msg, TransitionBatch):
        meta.update(actor_id=msg.actor_id, seq=str(msg.seq))
    elif isinstance(msg, SampleBatch):
        meta.update(
            learner_id=msg.learner_id, seq=str(msg.seq), actor_id=msg.batch.actor_id, batch_seq=str(msg.batch.seq)
        )
    elif isinstance(msg, PriorityUpdate):
        meta.update(learner_id=msg.learner_id)
    elif isinstance(msg, Weights):
        meta.update(weights_version=str(msg.version), learner_id=msg.learner_id)
    else:
        raise TypeError(f"not a bus message: {type(msg).__name__}")
    return _st_save(tensors_of(msg), meta)


def tensors_of(msg: Message) -> dict[str, Tensor]:
    """A binary message's tensors by their names on the wire (empty for JSON messages)."""
    if isinstance(msg, TransitionBatch):
        return to_flat(msg.data)
    if isinstance(msg, SampleBatch):
        return {**to_flat(msg.batch.data), "index": msg.index, "priority_weight": msg.priority_weight}
    if isinstance(msg, PriorityUpdate):
        return {"index": msg.index, "priority": msg.priority}
    if isinstance(msg, Weights):
        return dict(msg.state)
    return {}


def _check(msg: Message, dims: RunDims | None, reference: Mapping[str, Tensor] | None) -> None:
    if isinstance(msg, TransitionBatch):
        v.check_transitions(msg, dims)
    elif isinstance(msg, SampleBatch):
        v.check_sample(msg, dims)
    elif isinstance(msg, PriorityUpdate):
        v.check_priorities(msg)
    elif isinstance(msg, Weights):
        v.check_weights(msg, reference)
    elif isinstance(msg, JSON_TYPES):
        check_control(msg)
    else:
        raise TypeError(f"not a bus message: {type(msg).__name__}")


def _str_meta(meta: dict[str, object], key: str) -> str:
    value = meta.get(key)
    if not isinstance(value, str):
        raise v.Invalid(f"metadata {key!r} is missing")
    return value


def _int_meta(meta: dict[str, object], key: str) -> int:
    try:
        return int(_str_meta(meta, key))
    except ValueError:
        raise v.Invalid(f"metadata {key!r} is not an integer") from None


def _tensors(data: bytes, header: dict[str, object], names: tuple[str, ...] | None) -> dict[str, Tensor]:
    _check_header(header, len(data) - 8 - int.from_bytes(data[:8], "little"))
    present = set(header) - {"__metadata__"}
    if names is not None and present != set(names):
        missing, extra = sorted(set(names) - present), sorted(present - set(names))
        raise v.Invalid(f"tensors missing {missing}" + (f", unexpected {extra}" if extra else ""))
    try:
        return load_safetensors(bytes(data))
    except (SafetensorError, ValueError, RuntimeError, OverflowError) as exc:
        raise v.Invalid(f"safetensors payload rejected: {str(exc).splitlines()[0][:200]}") from None


def _build(
    schema: str, data: bytes, header: dict[str, object] | None, body: dict[str, object] | None, dims: RunDims | None
) -> Message:
    """The message; transitions are validated on their flat tensors here, before a TensorDict is
    built of them (cheaper, and nothing unchecked is ever nested)."""
    if body is not None:
        return build_control(schema, body)
    assert header is not None
    meta = header["__metadata__"]
    assert isinstance(meta, dict)
    if schema == TransitionBatch.SCHEMA:
        t = _tensors(data, header, _TRANSITION_NAMES)
        n = v.check_transition_tensors(t, dims)
        actor_id, seq = _str_meta(meta, "actor_id"), _int_meta(meta, "seq")
        v.check_ident_seq(actor_id, seq)
        return TransitionBatch(from_flat(t, n), actor_id=actor_id, seq=seq)
    if schema == SampleBatch.SCHEMA:
        t = _tensors(data, header, _TRANSITION_NAMES + ("index", "priority_weight"))
        index, weight = t.pop("index"), t.pop("priority_weight")
        n = v.check_transition_tensors(t, dims, "batch.")
        actor_id, batch_seq = _str_meta(meta, "actor_id"), _int_meta(meta, "batch_seq")
        v.check_ident_seq(actor_id, batch_seq, "batch.")
        batch = TransitionBatch(from_flat(t, n), actor_id=actor_id, seq=batch_seq)
        msg = SampleBatch(batch, index, weight, _str_meta(meta, "learner_id"), _int_meta(meta, "seq"))
        v.check_sample_fields(msg, n)
        return msg
    if schema == PriorityUpdate.SCHEMA:
        t = _tensors(data, header, ("index", "priority"))
        return PriorityUpdate(t["index"], t["priority"], _str_meta(meta, "learner_id"))
    t = _tensors(data, header, None)
    return Weights(_int_meta(meta, "weights_version"), t, _str_meta(meta, "learner_id"))


@overload
def decode(
    data: bytes,
    expected: type[M],
    dims: RunDims | None = None,
    max_bytes: int = DEFAULT_MAX_BYTES,
    source: str = "",
    reference: Mapping[str, Tensor] | None = None,
) -> M: ...


@overload
def decode(
    data: bytes,
    expected: None = None,
    dims: RunDims | None = None,
    max_bytes: int = DEFAULT_MAX_BYTES,
    source: str = "",
    reference: Mapping[str, Tensor] | None = None,
) -> Message: ...


def decode(
    data: bytes,
    expected: type[Any] | None = None,  # type[M] | None: the overloads above
    dims: RunDims | None = None,
    max_bytes: int = DEFAULT_MAX_BYTES,
    source: str = "",
    reference: Mapping[str, Tensor] | None = None,
) -> Message:
    """Validate and decode one message.

    Args:
        data: the bytes as received.
        expected: the message class the key should carry; any other schema is rejected.
        dims: the run's dimensions; without them shapes are only checked against each other.
        max_bytes: messages larger than this are rejected before anything is parsed.
        source: where the bytes came from (a key), quoted in errors.
        reference: for ``Weights``, a state dict whose names, shapes and dtypes must match.

    Raises:
        BusDecodeError: on the first problem found, naming it and ``source``.
    """
    where = source or "<bytes>"
    try:
        cls, header, body = open_envelope(data, expected, max_bytes)
        msg = _build(cls.SCHEMA, data, header, body, dims)
        if not isinstance(msg, (TransitionBatch, SampleBatch)):  # those were checked while built
            _check(msg, dims, reference)
    except v.Invalid as exc:
        raise BusDecodeError(f"{where}: {exc}") from None
    except TypeError as exc:  # a JSON field of the wrong type reaching a dataclass
        raise BusDecodeError(f"{where}: malformed message ({exc})") from None
    return msg
