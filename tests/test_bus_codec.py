"""Codec: every message type round-trips; every kind of bad input is rejected with its own reason."""

from __future__ import annotations

import dataclasses
import json

import pytest
import safetensors.torch
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from risnoma.bus.net.keys import KEY_SPECS, KEY_TABLE, Keys, kind_of_key, qos
from risnoma.bus.testing import messages_equal, sample_messages, transition_batch
from risnoma.bus.wire.codec import BusDecodeError, decode, encode, schema_of
from risnoma.bus.wire.messages import Demand, Metrics, PriorityUpdate, RunDims, SampleBatch, TransitionBatch, Weights
from risnoma.bus.wire.schemas import JSON_SCHEMAS, schema_record

DIMS = RunDims()
MESSAGES = sample_messages(DIMS)


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_round_trip(msg: object) -> None:
    data = encode(msg)
    assert schema_of(data) == (msg.SCHEMA, msg.VERSION)
    assert messages_equal(decode(data, type(msg), DIMS, source="k"), msg)
    assert b"pickle" not in data and not data.startswith(b"\x80")  # no pickle protocol header


def test_encoding_is_standard_safetensors() -> None:
    w = MESSAGES[3]
    assert all(torch.equal(t, w.state[k]) for k, t in safetensors.torch.load(encode(w)).items())
    bf = Weights(1, {"x": torch.randn(3, 2).to(torch.bfloat16)}, "l0")
    assert messages_equal(decode(encode(bf)), bf)


def test_round_trip_of_views_sharing_storage() -> None:
    x = torch.randn(9, DIMS.obs_dim)
    tb = transition_batch(8)
    tb.data.set("observation", x[:-1])
    tb.data.set(("next", "observation"), x[1:])
    assert torch.equal(decode(encode(tb)).data["next", "observation"], x[1:])


def _retensor(data: bytes, changes: dict[str, torch.Tensor | None]) -> bytes:
    """Re-pack a safetensors message with some tensors replaced or (None) removed."""
    n = int.from_bytes(data[:8], "little")
    meta = json.loads(data[8 : 8 + n])["__metadata__"]
    tensors = safetensors.torch.load(data)
    for k, t in changes.items():
        if t is None:
            tensors.pop(k)
        else:
            tensors[k] = t
    return safetensors.torch.save(tensors, metadata=meta)


def _remeta(data: bytes, **meta: str) -> bytes:
    n = int.from_bytes(data[:8], "little")
    old = json.loads(data[8 : 8 + n])["__metadata__"]
    return safetensors.torch.save(safetensors.torch.load(data), metadata={**old, **meta})


TB = encode(MESSAGES[0])
B = len(MESSAGES[0])
ACTION = MESSAGES[0].data["action"]
TWO_CHOICES = ACTION.clone()
TWO_CHOICES[2, sum(DIMS.nvec[:4]) : sum(DIMS.nvec[:5])] = True  # branch 4: every choice at once (a tie)
NO_CHOICE = ACTION.clone()
NO_CHOICE[2, sum(DIMS.nvec[:4]) : sum(DIMS.nvec[:5])] = False

INVALID = {
    "corrupted": (b"\x13" * 40 + TB[40:], "neither safetensors nor JSON"),
    "truncated": (TB[: len(TB) // 2], "data offsets outside the message (truncated?)"),
    "truncated_header": (TB[:30], "neither safetensors nor JSON"),
    "empty": (b"", "neither safetensors nor JSON"),
    "wrong_schema": (_remeta(TB, schema="risnoma.Nope"), "unknown schema 'risnoma.Nope'"),
    "wrong_version": (_remeta(TB, version="1"), "version 1 is not supported"),
    "missing_key": (_retensor(TB, {"next.reward": None}), "tensors missing ['next.reward']"),
    "renamed_key": (
        _retensor(TB, {"next.reward": None, "reward": torch.zeros(B, 1)}),
        "tensors missing ['next.reward'], unexpected ['reward']",
    ),
    "missing_meta": (_remeta(TB, seq="x"), "metadata 'seq' is not an integer"),
    "wrong_dtype": (_retensor(TB, {"action": ACTION.int()}), "action has dtype torch.int32"),
    "inconsistent_shapes": (_retensor(TB, {"next.reward": torch.zeros(B + 1, 1)}), "next.reward has shape [9, 1]"),
    "wrong_obs_dim": (
        _retensor(TB, {"observation": torch.zeros(B, 5), "next.observation": torch.zeros(B, 5)}),
        "observation has shape [8, 5]",
    ),
    "nan": (_retensor(TB, {"next.reward": torch.full((B, 1), float("nan"))}), "next.reward holds NaN"),
    "two_choices_in_a_branch": (
        _retensor(TB, {"action": TWO_CHOICES}),
        "action[2] has 5 choices in branch 4 (of size 5); exactly one per branch",
    ),
    "no_choice_in_a_branch": (_retensor(TB, {"action": NO_CHOICE}), "action[2] has 0 choices in branch 4"),
    "zero_priority": (_retensor(TB, {"priority": torch.zeros(B)}), "priority must be > 0"),
    "zero_steps": (
        _retensor(TB, {"steps_to_next_obs": torch.zeros(B, dtype=torch.int64)}),
        "steps_to_next_obs must lie in [1, 64]",
    ),
    "huge_steps": (
        _retensor(TB, {"steps_to_next_obs": torch.full((B,), 2**40, dtype=torch.int64)}),
        "steps_to_next_obs must lie in [1, 64]",
    ),
    "terminated_not_done": (
        _retensor(
            TB,
            {"next.terminated": torch.ones(B, 1, dtype=torch.bool), "next.done": torch.zeros(B, 1, dtype=torch.bool)},
        ),
        "next.terminated is set where next.done is not",
    ),
    "json_nan": (
        b'{"schema":"risnoma.Metrics","version":1,"role":"a","ident":"0","time":NaN,"values":{}}',
        "NaN, which is not a finite number",
    ),
    "json_missing": (b'{"schema":"risnoma.Demand","version":1,"learner_id":"l0"}', "fields missing ['credits']"),
    "json_negative_credits": (
        b'{"schema":"risnoma.Demand","version":1,"learner_id":"l0","credits":-1}',
        "credits must be an integer >= 0",
    ),
    "json_wrong_version": (
        b'{"schema":"risnoma.Demand","version":7,"learner_id":"l0","credits":1}',
        "version 7 is not supported",
    ),
    "json_not_object": (b"[1, 2]", "neither safetensors nor JSON"),
    "ack_range_backwards": (
        b'{"schema":"risnoma.Ack","version":1,"replay_id":"r0","acked":{"0":[[5,2]]},"refused":{}}',
        "has lo > hi",
    ),
    "ack_negative": (
        b'{"schema":"risnoma.Ack","version":1,"replay_id":"r0","acked":{"0":[[-1,2]]},"refused":{}}',
        "lo must be an integer >= 0",
    ),
    "ack_not_a_range": (
        b'{"schema":"risnoma.Ack","version":1,"replay_id":"r0","acked":{"0":[7]},"refused":{}}',
        "a range must be [lo, hi]",
    ),
    "ack_too_many_ranges": (
        b'{"schema":"risnoma.Ack","version":1,"replay_id":"r0","acked":{"0":['
        + b",".join([b"[1,1]"] * 65)
        + b']},"refused":{}}',
        "at most 64 ranges",
    ),
}


@pytest.mark.parametrize("case", sorted(INVALID))
def test_invalid_is_rejected_with_its_reason(case: str) -> None:
    data, reason = INVALID[case]
    with pytest.raises(BusDecodeError) as err:
        decode(data, dims=DIMS, source="risnoma/t/transitions/a0")
    assert reason in str(err.value)
    assert str(err.value).startswith("risnoma/t/transitions/a0: ")


def test_oversize_rejected_before_parsing() -> None:
    with pytest.raises(BusDecodeError, match="exceeds the limit of 1000 bytes"):
        decode(TB, max_bytes=1000, source="k")


def test_expected_type_enforced() -> None:
    with pytest.raises(BusDecodeError, match="expected risnoma.SampleBatch"):
        decode(TB, expected=SampleBatch)


def test_sample_and_priority_specific_checks() -> None:
    sb = encode(MESSAGES[1])
    with pytest.raises(BusDecodeError, match="index holds a negative"):
        decode(_retensor(sb, {"index": -torch.ones(B, dtype=torch.int64)}))
    with pytest.raises(BusDecodeError, match="priority_weight holds NaN"):
        decode(_retensor(sb, {"priority_weight": torch.full((B,), float("inf"))}))
    pu = encode(MESSAGES[2])
    with pytest.raises(BusDecodeError, match=r"priority has shape \[3\]"):
        decode(_retensor(pu, {"priority": torch.ones(3)}))


def test_weights_checked_against_reference() -> None:
    w: Weights = MESSAGES[3]
    data = encode(w)
    ref = {k: v.clone() for k, v in w.state.items()}
    assert decode(data, reference=ref).version == 12
    with pytest.raises(BusDecodeError, match=r"the model has torch.float32\[2, 2\]"):
        decode(data, reference={**ref, "0.weight": torch.zeros(2, 2)})
    with pytest.raises(BusDecodeError, match="missing"):
        decode(data, reference={**ref, "extra": torch.zeros(1)})
    bad = dict(w.state, **{"0.bias": torch.tensor([1.0, float("nan"), 0.0])})
    with pytest.raises(BusDecodeError, match="NaN"):
        decode(_retensor(data, {"0.bias": bad["0.bias"]}))


def test_encode_refuses_invalid_messages() -> None:
    with pytest.raises(ValueError, match="priority must be > 0"):
        zero = MESSAGES[0].data.clone().set("priority", torch.zeros(B))
        encode(dataclasses.replace(MESSAGES[0], data=zero), validate=True)
    with pytest.raises(ValueError, match="finite number"):
        encode(Metrics("a", "0", 1.0, {"loss": float("nan")}), validate=True)
    with pytest.raises(ValueError, match="not JSON compliant"):
        encode(Metrics("a", "0", 1.0, {"loss": float("nan")}))
    with pytest.raises(ValueError, match="credits"):
        encode(Demand("l0", -2), validate=True)


def test_keys_and_table() -> None:
    keys = Keys("r1")
    assert keys.transitions("a3") == "risnoma/r1/transitions/a3"
    assert keys.endpoints() == "risnoma/r1/predictor/endpoints"
    assert keys.everything() == "risnoma/r1/**"
    assert keys.metrics("actor", "0") == "risnoma/r1/metrics/actor/0"
    assert kind_of_key(keys.batches("l0")) == "batches" and keys.kind_of(keys.demand("l0")) == "demand"
    assert kind_of_key("risnoma/r1/nothing") is None
    with pytest.raises(ValueError, match="bad actor id"):
        keys.transitions("a/b")
    assert {s.kind for s in KEY_TABLE} >= {"transitions", "weights", "metrics", "alive"}
    assert "reliability" in qos("transitions") and "reliability" not in qos("weights", for_put=True)
    assert str(qos("weights")["congestion_control"]).endswith("DROP")
    for spec in KEY_TABLE:
        if spec.message.startswith("risnoma."):
            encoding, _, data = schema_record(spec.message)
            assert encoding in ("jsonschema", "x-risnoma-safetensors") and json.loads(data)
    assert set(JSON_SCHEMAS) == {"risnoma.Demand", "risnoma.Endpoints", "risnoma.Metrics", "risnoma.Ack"}
    assert KEY_SPECS["demand"].express


SEEDS = [encode(m) for m in MESSAGES]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.sampled_from(SEEDS),
    pos=st.integers(0, 10**6),
    junk=st.binary(min_size=1, max_size=16),
    cut=st.integers(0, 10**6),
    mode=st.sampled_from(["flip", "insert", "truncate", "splice"]),
)
def test_fuzz_mutated_messages(seed: bytes, pos: int, junk: bytes, cut: int, mode: str) -> None:
    i = pos % len(seed)
    data = {
        "flip": seed[:i] + junk + seed[i + len(junk) :],
        "insert": seed[:i] + junk + seed[i:],
        "truncate": seed[: cut % len(seed)],
        "splice": seed[:i] + seed[cut % len(seed) :],
    }[mode]
    try:
        decode(data, dims=DIMS, source="fuzz")
    except BusDecodeError:
        pass


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=512))
def test_fuzz_random_bytes(data: bytes) -> None:
    try:
        decode(data, source="fuzz")
        schema_of(data)
    except BusDecodeError:
        pass


JSONISH = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(
    schema=st.sampled_from(["risnoma.Demand", "risnoma.Endpoints", "risnoma.Metrics", "x"]),
    fields=st.dictionaries(
        st.sampled_from(["learner_id", "credits", "sets", "report", "role", "ident", "time", "values", "version"]),
        JSONISH,
        max_size=8,
    ),
)
def test_fuzz_json_messages(schema: str, fields: dict[str, object]) -> None:
    body = {"schema": schema, "version": 1, **fields}
    try:
        decode(json.dumps(body).encode(), source="fuzz")
    except BusDecodeError:
        pass


def test_deeply_nested_json_is_rejected_cleanly() -> None:
    with pytest.raises(BusDecodeError):
        decode(b'{"schema":"risnoma.Endpoints","version":1,"sets":' + b"[" * 100000 + b"]" * 100000 + b"}")


def test_priority_update_type() -> None:
    pu = PriorityUpdate(torch.arange(3), torch.ones(3), "l1")
    assert messages_equal(decode(encode(pu), PriorityUpdate), pu)
    assert isinstance(decode(encode(MESSAGES[0]), TransitionBatch, DIMS), TransitionBatch)


def test_endpoints_report_must_hold_finite_numbers() -> None:
    base = b'{"schema":"risnoma.Endpoints","version":1,"sets":[[[1.0,5.5,1.0,0.5]]],"report":'
    assert decode(base + b'{"rmse":{"lstm":0.1},"ok":true,"n":[1,2]}}').report["rmse"]["lstm"] == 0.1
    for bad, where in ((b'{"rmse":{"lstm":1e400}}}', "report.rmse.lstm"), (b'{"w":[0.5,NaN]}}', "NaN")):
        with pytest.raises(BusDecodeError, match=where):
            decode(base + bad, source="test")
