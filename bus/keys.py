"""Every Zenoh key of a run, who publishes and subscribes to it, and its QoS, in one place.

All traffic of a run lives under ``risnoma/<run>/`` so one wildcard subscriber (the recorder)
sees it all. Roles build keys through :class:`Keys` and take their QoS from :func:`qos`, so the
choices below are made once.
"""
from __future__ import annotations

import dataclasses
import re

import zenoh

PREFIX = "risnoma"
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def _chunk(value: str, what: str) -> str:
    """Check that ``value`` is one plain key-expression chunk (no '/', wildcards or '$')."""
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ValueError(f"bad {what} {value!r}: use letters, digits, '_', '-' or '.' only")
    return value


@dataclasses.dataclass(frozen=True)
class KeySpec:
    """One row of the key table.

    Attributes:
        kind: short name used by :func:`qos` and the recorder (``"transitions"``, ...).
        pattern: the key under the run prefix; ``<x>`` marks one chunk filled per process.
        publisher: which role puts on it.
        subscribers: which roles listen.
        message: the schema name carried (``bus.messages`` class ``SCHEMA``), or a note.
        reliable: RELIABLE (True) or BEST_EFFORT (False) reliability.
        block: congestion control BLOCK (True: never drop) or DROP (latest wins under load).
        express: send without batching (small, latency-sensitive messages).
    """

    kind: str
    pattern: str
    publisher: str
    subscribers: tuple[str, ...]
    message: str
    reliable: bool
    block: bool
    express: bool


KEY_TABLE: tuple[KeySpec, ...] = (
    KeySpec("transitions", "transitions/<actor>", "actor", ("replay", "recorder"),
            "risnoma.TransitionBatch", reliable=True, block=True, express=False),
    KeySpec("demand", "replay/demand/<learner>", "learner", ("replay", "recorder"),
            "risnoma.Demand", reliable=True, block=True, express=True),
    KeySpec("batches", "replay/batches/<learner>", "replay", ("learner", "recorder"),
            "risnoma.SampleBatch", reliable=True, block=True, express=False),
    KeySpec("priorities", "replay/priorities", "learner", ("replay", "recorder"),
            "risnoma.PriorityUpdate", reliable=True, block=True, express=False),
    # Weights: latest wins. Under congestion an old version is dropped, never queued.
    KeySpec("weights", "weights", "learner", ("actor", "evaluator", "recorder"),
            "risnoma.Weights", reliable=True, block=False, express=False),
    KeySpec("endpoints", "predictor/endpoints", "predictor", ("actor", "evaluator", "recorder"),
            "risnoma.Endpoints", reliable=True, block=True, express=False),
    KeySpec("metrics", "metrics/<role>/<id>", "every process", ("recorder", "up"),
            "risnoma.Metrics", reliable=False, block=False, express=False),
    KeySpec("alive", "alive/<role>/<id>", "every process (liveliness token)", ("every process",),
            "liveliness token (no payload)", reliable=True, block=True, express=False),
)
KEY_SPECS: dict[str, KeySpec] = {spec.kind: spec for spec in KEY_TABLE}


def qos(key_kind: str, *, for_put: bool = False) -> dict[str, object]:
    """Keyword arguments for ``session.declare_publisher`` (or ``session.put``) for a key kind.

    Args:
        key_kind: a ``KeySpec.kind`` from :data:`KEY_TABLE`.
        for_put: leave out ``reliability``, which ``session.put`` does not take.

    Returns:
        ``congestion_control``, ``express`` and (unless ``for_put``) ``reliability``.
    """
    try:
        spec = KEY_SPECS[key_kind]
    except KeyError:
        raise ValueError(f"unknown key kind {key_kind!r}; known: {', '.join(KEY_SPECS)}") from None
    kwargs: dict[str, object] = {
        "congestion_control": zenoh.CongestionControl.BLOCK if spec.block else zenoh.CongestionControl.DROP,
        "express": spec.express,
    }
    if not for_put:
        kwargs["reliability"] = zenoh.Reliability.RELIABLE if spec.reliable else zenoh.Reliability.BEST_EFFORT
    return kwargs


class Keys:
    """Key expressions of one run, all under ``risnoma/<run>/``."""

    def __init__(self, run: str) -> None:
        self.run = _chunk(run, "run name")
        self.prefix = f"{PREFIX}/{self.run}"

    def _k(self, *chunks: str) -> str:
        return "/".join((self.prefix, *chunks))

    def transitions(self, actor_id: str) -> str:
        """Transitions published by one actor."""
        return self._k("transitions", _chunk(actor_id, "actor id"))

    def transitions_all(self) -> str:
        """Transitions of every actor (wildcard)."""
        return self._k("transitions", "*")

    def demand(self, learner_id: str) -> str:
        """A learner's credits for more batches."""
        return self._k("replay", "demand", _chunk(learner_id, "learner id"))

    def demand_all(self) -> str:
        """Demand of every learner (wildcard)."""
        return self._k("replay", "demand", "*")

    def batches(self, learner_id: str) -> str:
        """Sample batches sent by the replay to one learner."""
        return self._k("replay", "batches", _chunk(learner_id, "learner id"))

    def priorities(self) -> str:
        """Priority updates from learners to the replay."""
        return self._k("replay", "priorities")

    def weights(self) -> str:
        """The learner's versioned Q-network weights."""
        return self._k("weights")

    def endpoints(self) -> str:
        """The predictor's candidate endpoint sets."""
        return self._k("predictor", "endpoints")

    def metrics(self, role: str, ident: str) -> str:
        """One process's metrics."""
        return self._k("metrics", _chunk(role, "role"), _chunk(ident, "id"))

    def metrics_all(self) -> str:
        """Metrics of every process (wildcard)."""
        return self._k("metrics", "**")

    def alive(self, role: str, ident: str) -> str:
        """One process's liveliness token."""
        return self._k("alive", _chunk(role, "role"), _chunk(ident, "id"))

    def alive_role(self, role: str) -> str:
        """Liveliness tokens of every process of one role (wildcard)."""
        return self._k("alive", _chunk(role, "role"), "*")

    def alive_all(self) -> str:
        """Liveliness tokens of every process (wildcard)."""
        return self._k("alive", "**")

    def everything(self) -> str:
        """Every key of the run."""
        return self._k("**")

    def kind_of(self, key: str) -> str | None:
        """The ``KeySpec.kind`` of a concrete key of this run, or None if it is not one of ours."""
        prefix = self.prefix + "/"
        if not key.startswith(prefix):
            return None
        return kind_of_suffix(key[len(prefix):])


def kind_of_suffix(suffix: str) -> str | None:
    """The kind of a key given its part after ``risnoma/<run>/``."""
    parts = suffix.split("/")
    for spec in KEY_TABLE:
        pattern = spec.pattern.split("/")
        if len(pattern) == len(parts) and all(p.startswith("<") or p == q for p, q in zip(pattern, parts)):
            return spec.kind
    return None


def kind_of_key(key: str) -> str | None:
    """The kind of any ``risnoma/<run>/...`` key, whatever the run."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != PREFIX:
        return None
    return kind_of_suffix(parts[2])
