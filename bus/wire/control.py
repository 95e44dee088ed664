"""The JSON control messages (Demand, Ack, Endpoints, Metrics): encoded, checked and decoded
without torch. `up`, `status` and the fleet table read every role's metrics with this and stay
torch-free (importing torch costs a process ~4 s of CPU and ~360 MB); ``bus.wire.codec`` hands the JSON
half of its encode and decode here, so both paths run the same checks.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, TypeVar, overload

from risnoma.bus.wire.envelope import DEFAULT_MAX_BYTES, BusDecodeError, Invalid, open_envelope
from risnoma.bus.wire.messages import JSON_TYPES, MESSAGE_TYPES, Ack, Demand, Endpoints, Message, Metrics

M = TypeVar("M", bound=Message)


def check_ident(name: str, value: object) -> None:
    """An id on the wire: a non-empty string of at most 200 characters."""
    if not isinstance(value, str) or not value or len(value) > 200:
        raise Invalid(f"{name} must be a non-empty string of at most 200 characters, got {value!r}")


def check_count(name: str, value: object) -> None:
    """A count or sequence number on the wire: an integer >= 0 (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise Invalid(f"{name} must be an integer >= 0, got {value!r}")


def _number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise Invalid(f"{name} must be a finite number, got {value!r}")
    return float(value)


def check_demand(d: Demand) -> None:
    """Check a Demand: a learner id and credits >= 0."""
    check_ident("learner_id", d.learner_id)
    check_count("credits", d.credits)


def check_ack(a: Ack) -> None:
    """Check an Ack: a replay id, and at most 4096 actor ids each with at most 64 ranges [lo, hi]
    of seqs, 0 <= lo <= hi."""
    check_ident("replay_id", a.replay_id)
    for name, table in (("acked", a.acked), ("refused", a.refused)):
        if not isinstance(table, dict) or len(table) > 4096:
            raise Invalid(f"{name} must be an object of at most 4096 actor ids")
        for actor_id, ranges in table.items():
            check_ident(f"{name} actor id", actor_id)
            if not isinstance(ranges, list) or len(ranges) > 64:
                raise Invalid(f"{name}[{actor_id!r}] must be a list of at most 64 ranges")
            for r in ranges:
                if not isinstance(r, list) or len(r) != 2:
                    raise Invalid(f"{name}[{actor_id!r}]: a range must be [lo, hi], got {r!r}")
                check_count(f"{name}[{actor_id!r}] lo", r[0])
                check_count(f"{name}[{actor_id!r}] hi", r[1])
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
    check_ident("role", m.role)
    check_ident("ident", m.ident)
    _number("time", m.time)
    if not isinstance(m.values, dict):
        raise Invalid(f"values must be an object, got {type(m.values).__name__}")
    for key, value in m.values.items():
        if not isinstance(key, str) or not key:
            raise Invalid(f"metric name {key!r} must be a non-empty string")
        if not isinstance(value, (str, bool)):
            _number(f"values[{key!r}]", value)


def check_control(msg: Message) -> None:
    """Run the checks of a JSON message's type; TypeError for any other message."""
    if isinstance(msg, Demand):
        check_demand(msg)
    elif isinstance(msg, Endpoints):
        check_endpoints(msg)
    elif isinstance(msg, Metrics):
        check_metrics(msg)
    elif isinstance(msg, Ack):
        check_ack(msg)
    else:
        raise TypeError(f"not a JSON bus message: {type(msg).__name__}")


def encode_control(msg: Message) -> bytes:
    """A JSON message's bytes (NaN and inf refused, as JSON has none)."""
    if not isinstance(msg, JSON_TYPES):
        raise TypeError(f"not a JSON bus message: {type(msg).__name__}")
    body = {"schema": msg.SCHEMA, "version": msg.VERSION, **dataclasses.asdict(msg)}
    return json.dumps(body, allow_nan=False, separators=(",", ":")).encode()


def build_control(schema: str, body: dict[str, object]) -> Message:
    """The message a JSON body describes: exactly its type's fields (its values still unchecked)."""
    cls = MESSAGE_TYPES[schema]
    fields = {f.name for f in dataclasses.fields(cls)}
    given = set(body) - {"schema", "version"}
    if given != fields:
        raise Invalid(f"fields missing {sorted(fields - given)}, unexpected {sorted(given - fields)}")
    values: dict[str, Any] = {k: body[k] for k in fields}  # unchecked until check_control
    return cls(**values)


@overload
def decode_control(data: bytes, expected: type[M], max_bytes: int = DEFAULT_MAX_BYTES, source: str = "") -> M: ...


@overload
def decode_control(
    data: bytes, expected: None = None, max_bytes: int = DEFAULT_MAX_BYTES, source: str = ""
) -> Message: ...


def decode_control(
    data: bytes, expected: type[Any] | None = None, max_bytes: int = DEFAULT_MAX_BYTES, source: str = ""
) -> Message:
    """Validate and decode one JSON message, as ``bus.wire.codec.decode`` does, without torch.

    Raises:
        BusDecodeError: on the first problem found (a binary message among them), naming ``source``.
    """
    try:
        cls, header, body = open_envelope(data, expected, max_bytes)
        if cls not in JSON_TYPES or body is None:
            raise Invalid(f"{cls.SCHEMA} is a binary message (bus.wire.codec decodes it)")
        msg = build_control(cls.SCHEMA, body)
        check_control(msg)
    except Invalid as exc:
        raise BusDecodeError(f"{source or '<bytes>'}: {exc}") from None
    except TypeError as exc:  # a JSON field of the wrong type reaching a dataclass
        raise BusDecodeError(f"{source or '<bytes>'}: malformed message ({exc})") from None
    return msg


__all__ = ["build_control", "check_control", "check_count", "check_ident", "decode_control", "encode_control"]
