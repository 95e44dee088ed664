"""`risnoma secure init` and `--secure`: mutual TLS and the router's access rules, over a live router.

The router is the real `risnoma router --secure DIR` process; the clients are plain Zenoh sessions
of this process holding one role's certificate each (or none, or another CA's), as an outsider's
client would.
"""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from risnoma.bus.net.keys import KEY_TABLE
from risnoma.bus.net.secure import IDENTITIES, ROLES, init, rules_for
from risnoma.bus.net.session import BusConfig, BusConnectError, BusSecurity, open_session
from risnoma.bus.testing import free_port, stop_process

pytestmark = [pytest.mark.timeout(180), pytest.mark.xdist_group("processes")]
RUN = "sec"


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("secure") / "certs"
    init(out)
    return out


@pytest.fixture(scope="module")
def router(folder):  # type: ignore[no-untyped-def]
    """`risnoma router --secure DIR` on a free loopback port; yields its tls/ endpoint."""
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "risnoma.deploy.cli",
            "router",
            "--secure",
            str(folder),
            "--listen",
            f"tcp/127.0.0.1:{port}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    endpoint = f"tls/127.0.0.1:{port}"
    try:
        open_session(_bus(folder, endpoint, timeout=60.0), "observer").close()  # up and answering
        yield endpoint
    finally:
        stop_process(proc, timeout=20)


def _bus(folder: Path | None, endpoint: str, timeout: float = 5.0, **security: str) -> BusConfig:
    return BusConfig(
        connect=[endpoint],
        connect_timeout_s=timeout,
        run=RUN,
        security=BusSecurity(secure=str(folder) if folder else None, **security),
    )


def _delivered(cases: list[tuple[zenoh.Session, zenoh.Session, str, str]], wait_s: float = 1.0) -> list[bool]:
    """For each of `cases` (publisher, subscriber's session, key, subscription): whether its put
    reached its subscriber. Every subscription is declared, every put made, then one window of
    `wait_s` for all (a delivery on loopback takes milliseconds). Each case puts its own payload and
    counts only that: subscriptions overlap, and a session delivers its own puts to itself."""
    got = [0] * len(cases)

    def count(k: int) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            got[k] += sample.payload.to_bytes() == b"case %d" % k

        return on_sample

    subscribers = [sub.declare_subscriber(sub_key, count(k)) for k, (_, sub, _, sub_key) in enumerate(cases)]
    try:
        time.sleep(0.5)
        for k, (pub, _, key, _) in enumerate(cases):
            pub.put(key, b"case %d" % k)
        time.sleep(wait_s)
        return [n > 0 for n in got]
    finally:
        for subscriber in subscribers:
            subscriber.undeclare()


def test_init_writes_a_ca_a_certificate_per_role_and_private_keys_0600(folder) -> None:
    assert {p.name for p in folder.iterdir()} == (
        {"ca.pem", "ca.key", "router.json5"} | {f"{i}.{ext}" for i in IDENTITIES for ext in ("pem", "key")}
    )
    for key in folder.glob("*.key"):
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, key
    config = zenoh.Config.from_file(str(folder / "router.json5"))  # what zenohd -c reads
    acl = json.loads(config.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert {s["cert_common_names"][0] for s in acl["subjects"]} == set(IDENTITIES)
    proc = subprocess.run(
        [sys.executable, "-m", "risnoma.deploy.cli", "secure", "init", str(folder)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "already holds a CA" in proc.stderr  # nothing overwritten by accident


def test_rules_follow_the_key_table() -> None:
    """Each role may put exactly the kinds it publishes (its own metrics and tokens only)."""

    def puts(identity: str) -> set[str]:
        return {
            k
            for r in rules_for(identity)
            if "put" in r["messages"] and r["flows"] == ["ingress"]
            for k in r["key_exprs"]
        }

    for role in ROLES:
        published = {
            spec.kind
            for spec in KEY_TABLE
            if not spec.liveliness and (role in spec.publishers or "*" in spec.publishers)
        }
        allowed = puts(role)
        assert len(allowed) == len(published), (role, allowed)
        assert f"risnoma/*/metrics/{role}/*" in allowed
    assert puts("actor") == {"risnoma/*/transitions/*", "risnoma/*/metrics/actor/*"}
    assert "risnoma/*/weights" in puts("learner") and "risnoma/*/weights" not in puts("actor")
    assert puts("observer") == {"risnoma/*/metrics/observer/*"}


def test_roles_put_what_they_publish_and_nothing_else(folder, router) -> None:
    actor = open_session(_bus(folder, router), "actor")
    learner = open_session(_bus(folder, router), "learner")
    recorder = open_session(_bus(folder, router), "recorder")
    try:
        allowed = [
            (actor, recorder, f"risnoma/{RUN}/transitions/0", f"risnoma/{RUN}/**"),
            (learner, actor, f"risnoma/{RUN}/weights", f"risnoma/{RUN}/weights"),
        ]
        refused = [
            # The attack of the issue: a client holding the actor's certificate puts weights.
            (actor, recorder, f"risnoma/{RUN}/weights", f"risnoma/{RUN}/**"),
            (actor, learner, f"risnoma/{RUN}/replay/batches/0", f"risnoma/{RUN}/replay/batches/0"),  # the replay's
            (actor, recorder, f"risnoma/{RUN}/metrics/learner/0", f"risnoma/{RUN}/**"),
            (actor, recorder, "outside/the/prefix", "**"),  # default deny
            (recorder, actor, f"risnoma/{RUN}/weights", f"risnoma/{RUN}/weights"),  # the recorder puts nothing
        ]
        assert _delivered(allowed + refused) == [True] * len(allowed) + [False] * len(refused)
    finally:
        for s in (actor, learner, recorder):
            s.close()


def test_a_client_without_a_certificate_or_from_another_ca_is_refused(folder, router, tmp_path) -> None:
    # A refused client tries until its connect timeout: 1.5 s, where an accepted one on loopback
    # is in within milliseconds (the roles' sessions above, 5 s).
    with pytest.raises(BusConnectError):  # TLS, but no client certificate
        open_session(_bus(None, router, timeout=1.5, root_ca=str(folder / "ca.pem")))
    with pytest.raises(BusConnectError):  # plain TCP on the TLS port
        open_session(_bus(None, router.replace("tls/", "tcp/"), timeout=1.5))
    other = tmp_path / "other"
    init(other)
    with pytest.raises(BusConnectError):  # a certificate of the same name from another CA
        open_session(
            _bus(
                None,
                router,
                timeout=1.5,
                root_ca=str(folder / "ca.pem"),
                cert=str(other / "learner.pem"),
                key=str(other / "learner.key"),
            )
        )


def test_secure_options_name_what_is_wrong(tmp_path, folder) -> None:
    with pytest.raises(ValueError, match="no such folder"):
        open_session(_bus(tmp_path / "missing", "tls/127.0.0.1:9"), "actor")
    partial = tmp_path / "partial"
    partial.mkdir()
    (partial / "ca.pem").write_bytes((folder / "ca.pem").read_bytes())
    with pytest.raises(ValueError, match="actor.pem is missing"):
        open_session(_bus(partial, "tls/127.0.0.1:9"), "actor")
    proc = subprocess.run(
        [sys.executable, "-m", "risnoma.deploy.cli", "router", "--zenoh-config", str(tmp_path / "nope.json5")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "nope.json5: no such file" in proc.stderr, proc.stderr
