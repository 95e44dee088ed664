"""Schema documents for MCAP: a JSON Schema per JSON message, a description per binary one.

The recorder registers one of these per channel, so a capture explains itself to other tools
(standard MCAP viewers plot ``risnoma.Metrics`` from its ``jsonschema``).
"""

from __future__ import annotations

import json

from risnoma.bus.wire.messages import (
    Ack,
    Demand,
    Endpoints,
    Message,
    Metrics,
    PriorityUpdate,
    SampleBatch,
    TransitionBatch,
    Weights,
)
from risnoma.bus.wire.transition import TRANSITION_FIELDS

BINARY_ENCODING = "safetensors"
BINARY_SCHEMA_ENCODING = "x-risnoma-safetensors"  # schema data: a JSON description of the tensors


def _header(cls: type[Message]) -> dict[str, object]:
    return {"schema": {"const": cls.SCHEMA}, "version": {"const": cls.VERSION}}


_ID = {"type": "string", "minLength": 1, "maxLength": 200}
_RANGES = {
    "type": "object",
    "maxProperties": 4096,
    "additionalProperties": {
        "type": "array",
        "maxItems": 64,
        "items": {"type": "array", "minItems": 2, "maxItems": 2, "items": {"type": "integer", "minimum": 0}},
    },
}

JSON_SCHEMAS: dict[str, dict[str, object]] = {
    Demand.SCHEMA: {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": Demand.SCHEMA,
        "type": "object",
        "additionalProperties": False,
        "required": ["schema", "version", "learner_id", "credits"],
        "properties": {**_header(Demand), "learner_id": _ID, "credits": {"type": "integer", "minimum": 0}},
    },
    Endpoints.SCHEMA: {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": Endpoints.SCHEMA,
        "type": "object",
        "additionalProperties": False,
        "required": ["schema", "version", "sets", "report"],
        "properties": {
            **_header(Endpoints),
            "sets": {
                "type": "array",
                "minItems": 1,
                "description": "S sets x X robots x [x0, y0, x1, y1] (m)",
                "items": {
                    "type": "array",
                    "minItems": 1,
                    "items": {"type": "array", "minItems": 4, "maxItems": 4, "items": {"type": "number"}},
                },
            },
            "report": {"type": "object"},
        },
    },
    Metrics.SCHEMA: {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": Metrics.SCHEMA,
        "type": "object",
        "additionalProperties": False,
        "required": ["schema", "version", "role", "ident", "time", "values"],
        "properties": {
            **_header(Metrics),
            "role": _ID,
            "ident": _ID,
            "time": {"type": "number", "description": "Unix time in seconds"},
            "values": {"type": "object", "additionalProperties": {"type": ["number", "string", "boolean"]}},
        },
    },
    Ack.SCHEMA: {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": Ack.SCHEMA,
        "type": "object",
        "additionalProperties": False,
        "required": ["schema", "version", "replay_id", "acked", "refused"],
        "properties": {
            **_header(Ack),
            "replay_id": _ID,
            "acked": {**_RANGES, "description": "actor id -> the last ranges [lo, hi] of batch seqs held on disk"},
            "refused": {**_RANGES, "description": "actor id -> ranges [lo, hi] of batch seqs received and refused"},
        },
    },
}

_TRANSITION_FIELDS = {f.name: {"dtype": f.dtype_name, "shape": ["B", *f.shape]} for f in TRANSITION_FIELDS}

BINARY_DESCRIPTIONS: dict[str, dict[str, object]] = {
    TransitionBatch.SCHEMA: {
        "doc": TransitionBatch.__doc__,
        "tensors": _TRANSITION_FIELDS,
        "metadata": {"schema": "name", "version": "int", "actor_id": "str", "seq": "int"},
    },
    SampleBatch.SCHEMA: {
        "doc": SampleBatch.__doc__,
        "tensors": {
            **_TRANSITION_FIELDS,
            "index": {"dtype": "int64", "shape": ["B"]},
            "priority_weight": {"dtype": "float32", "shape": ["B"]},
        },
        "metadata": {
            "schema": "name",
            "version": "int",
            "learner_id": "str",
            "seq": "int",
            "actor_id": "str (of the batch)",
            "batch_seq": "int",
        },
    },
    PriorityUpdate.SCHEMA: {
        "doc": PriorityUpdate.__doc__,
        "tensors": {"index": {"dtype": "int64", "shape": ["B"]}, "priority": {"dtype": "float32", "shape": ["B"]}},
        "metadata": {"schema": "name", "version": "int", "learner_id": "str"},
    },
    Weights.SCHEMA: {
        "doc": Weights.__doc__,
        "tensors": "one per state_dict entry, named as in the state_dict",
        "metadata": {"schema": "name", "version": "int", "weights_version": "int", "learner_id": "str"},
    },
}


def schema_record(name: str) -> tuple[str, str, bytes]:
    """``(schema encoding, message encoding, schema data)`` to register a schema in MCAP."""
    if name in JSON_SCHEMAS:
        return "jsonschema", "json", json.dumps(JSON_SCHEMAS[name], indent=1).encode()
    if name in BINARY_DESCRIPTIONS:
        return BINARY_SCHEMA_ENCODING, BINARY_ENCODING, json.dumps(BINARY_DESCRIPTIONS[name], indent=1).encode()
    raise KeyError(f"no schema named {name!r}")
