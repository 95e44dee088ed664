"""The envelope of a bus message, read without torch: which schema and version some bytes carry,
and whether their safetensors header or JSON body is well formed. The recorder, which stores
bytes as they travelled, needs no more than this (`bus.wire.codec` decodes the tensors).
"""

from __future__ import annotations

import json

from risnoma.bus.wire.messages import BINARY_TYPES, MESSAGE_TYPES, Message

DEFAULT_MAX_BYTES = 64 << 20
_ST_DTYPES = {"F64", "F32", "F16", "BF16", "I64", "I32", "I16", "I8", "U8", "BOOL"}


class Invalid(ValueError):
    """A message that breaks its schema; the text says how."""


class BusDecodeError(ValueError):
    """Bytes that are not a valid message; the text says what was wrong and where they came from."""


def _st_header(data: bytes) -> dict[str, object] | None:
    """The safetensors JSON header, None if ``data`` is not safetensors-shaped; raises Invalid if broken."""
    if len(data) < 10:
        return None
    n = int.from_bytes(data[:8], "little")
    if n > len(data) - 8 or data[8:9] != b"{":
        return None
    try:
        header = json.loads(bytes(data[8 : 8 + n]))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise Invalid(f"unreadable safetensors header ({exc.__class__.__name__})") from None
    if not isinstance(header, dict):
        raise Invalid("safetensors header is not an object")
    return header


def _json_body(data: bytes) -> dict[str, object]:
    def _no_constant(token: str) -> object:
        raise Invalid(f"JSON holds {token}, which is not a finite number")

    try:
        body = json.loads(bytes(data).decode("utf-8"), parse_constant=_no_constant)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise Invalid(f"neither safetensors nor valid JSON ({exc.__class__.__name__})") from None
    if not isinstance(body, dict):
        raise Invalid(f"JSON message is a {type(body).__name__}, not an object")
    return body


def _peek(data: bytes) -> tuple[str, int, dict[str, object] | None, dict[str, object] | None]:
    """(schema, version, safetensors header or None, JSON body or None)."""
    header = _st_header(data)
    if header is not None:
        meta = header.get("__metadata__")
        if not isinstance(meta, dict):
            raise Invalid("safetensors header has no __metadata__ with schema and version")
        schema, version, body = meta.get("schema"), meta.get("version"), None
        try:
            version = int(version)  # type: ignore[arg-type]  # any JSON value: int() raising is the check
        except (TypeError, ValueError):
            raise Invalid(f"metadata version {version!r} is not an integer") from None
    elif data[:1] == b"{":
        body = _json_body(data)
        schema, version = body.get("schema"), body.get("version")
    else:
        raise Invalid("neither safetensors nor JSON (corrupted or truncated)")
    if not isinstance(schema, str) or schema not in MESSAGE_TYPES:
        raise Invalid(f"unknown schema {schema!r}")
    if isinstance(version, bool) or not isinstance(version, int):
        raise Invalid(f"version {version!r} is not an integer")
    return schema, version, header, body


def open_envelope(
    data: bytes, expected: type[Message] | None, max_bytes: int
) -> tuple[type[Message], dict[str, object] | None, dict[str, object] | None]:
    """The first checks of every decode: bytes, size, schema (the one ``expected``, if given),
    version and encoding. Returns (message class, safetensors header or None, JSON body or None);
    raises Invalid."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise Invalid(f"payload is {type(data).__name__}, not bytes")
    if len(data) > max_bytes:
        raise Invalid(f"message of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    schema, version, header, body = _peek(data)
    cls = MESSAGE_TYPES[schema]
    if expected is not None and cls is not expected:
        raise Invalid(f"schema {schema}, expected {expected.SCHEMA}")
    if version != cls.VERSION:
        raise Invalid(f"{schema} version {version} is not supported (this build reads {cls.VERSION})")
    if (header is None) == (cls in BINARY_TYPES):
        raise Invalid(f"{schema} arrived in the wrong encoding")
    return cls, header, body


def schema_of(data: bytes, source: str = "") -> tuple[str, int]:
    """Cheaply read a message's ``(schema name, version)`` without decoding its tensors."""
    try:
        schema, version, _, _ = _peek(data)
    except Invalid as exc:
        raise BusDecodeError(f"{source or '<bytes>'}: {exc}") from None
    return schema, version


def batch_identity(data: bytes) -> tuple[str, int] | None:
    """The (actor_id, seq) a transition batch's metadata names, read from its header only (no
    tensors, no checks of them); None when the bytes are not one or those fields are unreadable.
    For acknowledging a batch the receiver refused, so that its sender does not keep it."""
    try:
        schema, _, header, _ = _peek(data)
    except Invalid:
        return None
    if schema != "risnoma.TransitionBatch" or header is None:
        return None
    meta = header["__metadata__"]
    if not isinstance(meta, dict):  # _peek checked it; narrowed for the type checker
        return None
    actor_id, seq = meta.get("actor_id"), meta.get("seq")
    if not isinstance(actor_id, str) or not isinstance(seq, str) or not seq.isascii() or not seq.isdigit():
        return None
    return actor_id, int(seq)


def _check_header(header: dict[str, object], size: int) -> None:
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        if not isinstance(entry, dict) or entry.get("dtype") not in _ST_DTYPES:
            raise Invalid(f"tensor {name!r} has a missing or unsupported dtype")
        shape, offsets = entry.get("shape"), entry.get("data_offsets")
        if not isinstance(shape, list) or any(isinstance(d, bool) or not isinstance(d, int) or d < 0 for d in shape):
            raise Invalid(f"tensor {name!r} has a bad shape {shape!r}")
        if (
            not isinstance(offsets, list)
            or len(offsets) != 2
            or not all(isinstance(o, int) and 0 <= o <= size for o in offsets)
            or offsets[0] > offsets[1]
        ):
            raise Invalid(f"tensor {name!r} has data offsets outside the message (truncated?)")


__all__ = ["Invalid", "BusDecodeError", "batch_identity", "open_envelope", "schema_of"]
