"""Every Zenoh key of a run, who publishes and subscribes to it, and its QoS, in one place.

All traffic of a run lives under ``risnoma/<run>/`` so one wildcard subscriber (the recorder)
sees it all. Roles build keys through :class:`Keys` and take their QoS from :func:`qos`, so the
choices below are made once.
"""

from __future__ import annotations

import dataclasses
import re
from typing import TypedDict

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
        publishers: the roles that put on it (``"*"``: every role); `bus.role.core.Role` refuses others.
        subscribers: the roles that listen (``"*"``: every role).
        message: the schema name carried (``bus.wire.messages`` class ``SCHEMA``), or a note.
        reliable: RELIABLE (True) or BEST_EFFORT (False) reliability.
        block: congestion control BLOCK (True: never drop) or DROP (latest wins under load).
        express: send without batching (small, latency-sensitive messages).
        order: what `start_order` makes of it: ``"subscribers first"`` (a stream nothing may miss:
            its subscribers are up before its publishers start), ``"publishers first"`` (a latest
            value late joiners fetch by query: its publishers are up before its subscribers
            start), or ``""`` (no order: sent on request, or best effort).
    """

    kind: str
    pattern: str
    publishers: tuple[str, ...]
    subscribers: tuple[str, ...]
    message: str
    reliable: bool
    block: bool
    express: bool
    order: str = ""

    @property
    def liveliness(self) -> bool:
        """A liveliness token's key (no payload, not a message stream)."""
        return self.message.startswith("liveliness")


KEY_TABLE: tuple[KeySpec, ...] = (
    KeySpec(
        "transitions",
        "transitions/<actor>",
        ("actor",),
        ("replay", "recorder"),
        "risnoma.TransitionBatch",
        reliable=True,
        block=True,
        express=False,
        order="subscribers first",
    ),
    KeySpec(
        "demand",
        "replay/demand/<learner>",
        ("learner",),
        ("replay", "recorder"),
        "risnoma.Demand",
        reliable=True,
        block=True,
        express=True,
        order="subscribers first",
    ),
    # Batches go out only against a learner's demand: no start order needed.
    KeySpec(
        "batches",
        "replay/batches/<learner>",
        ("replay",),
        ("learner", "recorder"),
        "risnoma.SampleBatch",
        reliable=True,
        block=True,
        express=False,
    ),
    KeySpec(
        "priorities",
        "replay/priorities",
        ("learner",),
        ("replay", "recorder"),
        "risnoma.PriorityUpdate",
        reliable=True,
        block=True,
        express=False,
        order="subscribers first",
    ),
    # Weights: latest wins. Under congestion an old version is dropped, never queued.
    KeySpec(
        "weights",
        "weights",
        ("learner",),
        ("actor", "recorder"),
        "risnoma.Weights",
        reliable=True,
        block=False,
        express=False,
        order="publishers first",
    ),
    # Endpoints: actors draw uniformly until the predictor (minutes of fitting) publishes.
    KeySpec(
        "endpoints",
        "predictor/endpoints",
        ("predictor",),
        ("actor", "learner", "recorder"),
        "risnoma.Endpoints",
        reliable=True,
        block=True,
        express=False,
    ),
    # What the replay holds on disk, per actor (repeated: latest wins); actors re-send the rest.
    # BLOCK: small and at most ten a second, and every actor reads them through a ring of one.
    KeySpec(
        "acks",
        "replay/acks",
        ("replay",),
        ("actor", "recorder"),
        "risnoma.Ack",
        reliable=True,
        block=True,
        express=True,
    ),
    KeySpec(
        "metrics",
        "metrics/<role>/<id>",
        ("*",),
        ("recorder",),
        "risnoma.Metrics",
        reliable=False,
        block=False,
        express=False,
    ),
    KeySpec(
        "alive",
        "alive/<role>/<id>",
        ("*",),
        ("*",),
        "liveliness token (no payload)",
        reliable=True,
        block=True,
        express=False,
    ),
    # An id held (or being claimed) by a process for its whole life: `bus.net.claim` hands out free ids.
    KeySpec(
        "claims",
        "claim/<role>/<id>/<nonce>",
        ("*",),
        ("*",),
        "liveliness token (no payload)",
        reliable=True,
        block=True,
        express=False,
    ),
)
KEY_SPECS: dict[str, KeySpec] = {spec.kind: spec for spec in KEY_TABLE}
ORDERS = ("subscribers first", "publishers first", "")


def _before(roles: set[str]) -> dict[str, set[str]]:
    """role -> the roles (of `roles`) that must be up before it starts, by the table's orders; a
    role that subscribes to every kind (the recorder) starts before every other."""
    before: dict[str, set[str]] = {r: set() for r in roles}
    everywhere = {r for r in roles if all(r in spec.subscribers for spec in KEY_TABLE if not spec.liveliness)}
    for spec in KEY_TABLE:
        if spec.order not in ORDERS:
            raise ValueError(f"key kind {spec.kind}: unknown order {spec.order!r}")
        if not spec.order:
            continue
        first, then = (
            (spec.subscribers, spec.publishers)
            if spec.order == "subscribers first"
            else (spec.publishers, spec.subscribers)
        )
        for late in then:
            for early in first:
                if late in roles and early in roles and early != late and late not in everywhere:
                    before[late].add(early)
    for r in roles:
        if r not in everywhere:
            before[r] |= everywhere
    return before


def start_order(roles: list[str] | set[str]) -> list[list[str]]:
    """The roles in layers: each layer's roles need only the earlier layers up (see
    `KeySpec.order`); stopping goes the other way, layer by layer from the last.

    Raises:
        ValueError: the table's orders form a cycle among `roles`.
    """
    before = _before(set(roles))
    layers: list[list[str]] = []
    placed: set[str] = set()
    while len(placed) < len(before):
        layer = sorted(r for r, need in before.items() if r not in placed and need <= placed)
        if not layer:
            raise ValueError(f"the key table's start orders form a cycle among {sorted(set(before) - placed)}")
        layers.append(layer)
        placed |= set(layer)
    return layers


def waited_for(roles: list[str] | set[str]) -> set[str]:
    """The roles some other role of `roles` must see alive before it starts."""
    return set().union(*_before(set(roles)).values())


class QoS(TypedDict, total=False):
    """The keyword arguments :func:`qos` gives."""

    congestion_control: zenoh.CongestionControl
    express: bool
    reliability: zenoh.Reliability


def qos(key_kind: str, *, for_put: bool = False) -> QoS:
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
    kwargs: QoS = {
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

    def acks(self) -> str:
        """The replay's acknowledgements (`Ack`)."""
        return self._k("replay", "acks")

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

    def claim(self, role: str, ident: str, nonce: str) -> str:
        """One process's claim on an id of its role (`bus.net.claim`)."""
        return self._k("claim", _chunk(role, "role"), _chunk(ident, "id"), _chunk(nonce, "nonce"))

    def claims(self, role: str, ident: str = "*") -> str:
        """The claims on one id of a role, or (default) on every id of it (wildcard)."""
        return self._k("claim", _chunk(role, "role"), ident if ident == "*" else _chunk(ident, "id"), "*")

    def everything(self) -> str:
        """Every key of the run."""
        return self._k("**")

    def kind_of(self, key: str) -> str | None:
        """The ``KeySpec.kind`` of a concrete key of this run, or None if it is not one of ours."""
        prefix = self.prefix + "/"
        if not key.startswith(prefix):
            return None
        return kind_of_suffix(key[len(prefix) :])


def kind_of_suffix(suffix: str) -> str | None:
    """The kind of a key given its part after ``risnoma/<run>/``."""
    parts = suffix.split("/")
    for spec in KEY_TABLE:
        pattern = spec.pattern.split("/")
        if len(pattern) == len(parts) and all(p.startswith("<") or p == q for p, q in zip(pattern, parts, strict=True)):
            return spec.kind
    return None


def kind_of_key(key: str) -> str | None:
    """The kind of any ``risnoma/<run>/...`` key, whatever the run."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != PREFIX:
        return None
    return kind_of_suffix(parts[2])
