"""Ids handed out through Zenoh liveliness: an actor started without `--id` takes the lowest free one.

A process holds its id with a liveliness token `claim/<role>/<id>/<nonce>` for its whole life
(Zenoh withdraws it when the process's session ends, however it ends). To take a free id:

1. read every claim of the role (and every `alive/<role>/<id>` token, for processes that declare no
   claim) and pick the lowest id nobody holds;
2. declare a claim on it with a fresh random nonce and wait `settle_s`, long enough for any claim
   declared at the same moment by another process to reach this one through the router;
3. read the claims on that id again: the smallest nonce keeps it; any other process withdraws its
   claim and goes back to 1 (the winner's claim now marks the id as taken).

Two processes starting at once thus never keep the same id. An explicit id (`--id 3`) is claimed
the same way but not contested: if another live process holds it, `claim_id` waits up to
`wait_s` for that claim to go (a restarted process whose old session is still closing) and then
raises `IdTaken`.
"""

from __future__ import annotations

import logging
import random
import time
import uuid

import zenoh

from risnoma.bus.net.keys import Keys

log = logging.getLogger(__name__)


class IdTaken(RuntimeError):
    """The id asked for is held by another live process of the role."""


def _ids_and_nonces(session: zenoh.Session, key: str, index: int, timeout: float) -> list[tuple[str, str]]:
    """(id, nonce) of every live token matching `key` (`nonce` empty for alive tokens)."""
    found = []
    for reply in session.liveliness().get(key, timeout=timeout):
        if reply.ok is None:
            continue
        parts = str(reply.ok.key_expr).split("/")
        found.append((parts[index], parts[index + 1] if index + 1 < len(parts) else ""))
    return found


def held_ids(session: zenoh.Session, keys: Keys, role: str, timeout: float = 1.0) -> set[str]:
    """Every id of `role` that a live process holds (claimed or alive)."""
    claims = _ids_and_nonces(session, keys.claims(role), 4, timeout)
    alive = _ids_and_nonces(session, keys.alive_role(role), 4, timeout)
    return {i for i, _ in claims} | {i for i, _ in alive}


def _rivals(session: zenoh.Session, keys: Keys, role: str, ident: str, timeout: float) -> set[str]:
    return {n for _, n in _ids_and_nonces(session, keys.claims(role, ident), 4, timeout)}


def claim_id(
    session: zenoh.Session,
    keys: Keys,
    role: str,
    ident: str | None = None,
    settle_s: float = 0.5,
    wait_s: float = 10.0,
    timeout: float = 1.0,
    attempts: int = 50,
) -> tuple[str, zenoh.LivelinessToken]:
    """Claim `ident` (or, when None, the lowest free integer id) for `role`; returns the id and the
    token that holds it (keep it referenced; undeclare it, or close the session, to give the id back).

    Raises:
        IdTaken: `ident` is held by another live process and stayed so for `wait_s`.
        RuntimeError: no free id was won in `attempts` rounds (a crowd starting at once).
    """
    nonce = uuid.uuid4().hex
    if ident is not None:
        deadline = time.monotonic() + wait_s
        while ident in held_ids(session, keys, role, timeout):
            if time.monotonic() > deadline:
                raise IdTaken(
                    f"{role} id {ident} is held by another live {role} of run {keys.run!r}; "
                    f"choose another id or leave --id out to take a free one"
                )
            time.sleep(0.25)
        return ident, session.liveliness().declare_token(keys.claim(role, ident, nonce))
    for _ in range(attempts):
        held = held_ids(session, keys, role, timeout)
        free = next(i for i in range(len(held) + 1) if str(i) not in held)
        token = session.liveliness().declare_token(keys.claim(role, str(free), nonce))
        time.sleep(settle_s)
        rivals = _rivals(session, keys, role, str(free), timeout)
        alive = {i for i, _ in _ids_and_nonces(session, keys.alive_role(role), 4, timeout)}
        if min(rivals | {nonce}) == nonce and str(free) not in alive:
            log.info("%s: claimed id %d (%d other id(s) held)", role, free, len(held))
            return str(free), token
        token.undeclare()
        time.sleep(random.uniform(0.0, settle_s))  # the losers do not all come back at once
    raise RuntimeError(f"no free {role} id won after {attempts} rounds")


__all__ = ["claim_id", "held_ids", "IdTaken"]
