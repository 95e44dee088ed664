"""Who may say what on the bus: a CA and one certificate per role, and the router's access rules.

`risnoma secure init DIR` writes, for any Zenoh client to use:

    DIR/ca.pem                      the CA every side verifies the other against (mutual TLS)
    DIR/<identity>.pem, .key        one certificate per identity below, common name = the identity
    DIR/router.json5                a complete Zenoh router config: tls/ listen endpoint, mutual
                                    TLS, and `access_control` generated from `bus.net.keys.KEY_TABLE`

Private keys are written 0600, the CA's key too (`ca.key`: keep it off the hosts that run roles).

The rules follow the key table: a role may put only the keys it publishes (and answer queries on
them), declare subscribers and queries only on what it reads, and hold liveliness tokens only
under its own role's name; everything else is denied. The recorder and the `observer` (the
identity of `risnoma up`'s own session and of `risnoma status`) read everything and put nothing;
`player` (`risnoma play`) may put any key of any run: it is an operator's credential. The router's
identity may do everything, for router-to-router links of a mesh.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import socket
from pathlib import Path
from typing import Any

from risnoma.bus.net.keys import KEY_TABLE, PREFIX, KeySpec

ROLES = ("actor", "replay", "learner", "predictor", "recorder")
"""The roles of the key table, each with its own certificate."""
IDENTITIES = ("router", *ROLES, "observer", "player")
"""Every certificate `init` writes (common name = the identity)."""
READ_ALL = ("recorder", "observer")
"""Identities that may subscribe to (and query) every key of a run and put nothing but their own
liveliness and metrics."""

_LIVELINESS_MSGS = ("liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
_ALL_MSGS = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", *_LIVELINESS_MSGS)


def _expr(spec: KeySpec, role: str) -> str:
    """The key expression of one row of the key table for `role`, for any run: `<role>` chunks
    become the role's own name (a role puts metrics and tokens only under its name), other `<x>`
    chunks a wildcard."""
    chunks = [role if c == "<role>" else ("*" if c.startswith("<") else c) for c in spec.pattern.split("/")]
    return "/".join((PREFIX, "*", *chunks))


def _any(spec: KeySpec) -> str:
    return "/".join((PREFIX, "*", *("*" if c.startswith("<") else c for c in spec.pattern.split("/"))))


def _includes(roles: tuple[str, ...], role: str) -> bool:
    return "*" in roles or role in roles


def rules_for(identity: str) -> list[dict[str, Any]]:
    """The allow rules of one identity (ids prefixed with it), from the key table."""
    everything = f"{PREFIX}/**"
    if identity == "router":
        return [
            {
                "id": "router-all",
                "permission": "allow",
                "flows": ["ingress", "egress"],
                "messages": list(_ALL_MSGS),
                "key_exprs": [everything],
            }
        ]
    sends: dict[str, set[str]] = {}  # message -> key expressions, client to router (ingress)
    gets: dict[str, set[str]] = {}  # message -> key expressions, router to client (egress)

    def allow(table: dict[str, set[str]], messages: tuple[str, ...], key: str) -> None:
        for m in messages:
            table.setdefault(m, set()).add(key)

    for spec in KEY_TABLE:
        if spec.liveliness:
            if identity != "player":
                allow(sends, ("liveliness_token",), _expr(spec, identity))
            watched = "/".join((PREFIX, "*", spec.pattern.split("/")[0], "**"))
            allow(sends, ("declare_liveliness_subscriber", "liveliness_query"), watched)
            allow(gets, ("liveliness_token", "reply", "declare_liveliness_subscriber"), watched)
            continue
        if identity == "player" or _includes(spec.publishers, identity):
            key = _any(spec) if identity == "player" else _expr(spec, identity)
            allow(sends, ("put", "delete", "declare_queryable", "reply"), key)
            allow(gets, ("declare_subscriber", "query"), key)
        if identity in READ_ALL or _includes(spec.subscribers, identity):
            key = _any(spec)
            allow(sends, ("declare_subscriber", "query"), key)
            allow(gets, ("put", "delete", "reply", "declare_queryable"), key)
    if identity in READ_ALL:  # one subscriber on risnoma/<run>/** (the recorder's, the fleet view's)
        allow(sends, ("declare_subscriber", "query"), f"{PREFIX}/*/**")
        allow(gets, ("put", "delete", "reply", "declare_queryable"), f"{PREFIX}/*/**")
    rules = []
    for flow, table in (("ingress", sends), ("egress", gets)):
        by_keys: dict[tuple[str, ...], list[str]] = {}
        for message, keys in table.items():
            by_keys.setdefault(tuple(sorted(keys)), []).append(message)
        for n, (exprs, messages) in enumerate(sorted(by_keys.items())):
            rules.append(
                {
                    "id": f"{identity}-{flow}-{n}",
                    "permission": "allow",
                    "flows": [flow],
                    "messages": sorted(messages),
                    "key_exprs": list(exprs),
                }
            )
    return rules


def access_control() -> dict[str, Any]:
    """Zenoh's `access_control` section: default deny, one subject per identity (by certificate
    common name), the rules of `rules_for` as its policy."""
    rules, subjects, policies = [], [], []
    for identity in IDENTITIES:
        mine = rules_for(identity)
        rules += mine
        subjects.append({"id": identity, "cert_common_names": [identity]})
        policies.append({"id": identity, "rules": [r["id"] for r in mine], "subjects": [identity]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def router_config(folder: Path, listen: list[str]) -> dict[str, Any]:
    """A complete Zenoh router config for the certificates in `folder` (absolute paths, so that
    `zenohd -c router.json5` reads it from anywhere)."""
    folder = folder.resolve()
    tls = {
        "root_ca_certificate": str(folder / "ca.pem"),
        "enable_mtls": True,
        "listen_certificate": str(folder / "router.pem"),
        "listen_private_key": str(folder / "router.key"),
        "connect_certificate": str(folder / "router.pem"),
        "connect_private_key": str(folder / "router.key"),
        "verify_name_on_connect": True,
    }
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
        "timestamping": {"enabled": True},
        "transport": {"link": {"tls": tls}},
        "access_control": access_control(),
    }


# ---- certificates ------------------------------------------------------------------------------
def _names(hosts: list[str]) -> list[Any]:
    from cryptography import x509

    out: list[Any] = []
    for host in dict.fromkeys(["localhost", "127.0.0.1", socket.gethostname(), *hosts]):
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            out.append(x509.DNSName(host))
    return out


def _write_private(path: Path, data: bytes) -> None:
    """Write `data` to `path` readable by its owner only (created 0600, never briefly wider)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def init(
    folder: Path, hosts: list[str] | None = None, days: int = 365, listen: str = "tls/0.0.0.0:7447", force: bool = False
) -> list[Path]:
    """Write the CA, a certificate per identity and router.json5 into `folder`; returns the files.

    Args:
        hosts: names and addresses the router is reached at, besides localhost, 127.0.0.1 and this
            machine's name (clients check the router's certificate against the name they connect to).
        days: validity of every certificate.
        listen: the router's listen endpoint in router.json5.
        force: replace the files of an earlier `init` (otherwise that is an error: the old CA's
            certificates may be in use on other hosts).

    Raises:
        FileExistsError: `folder` already holds a CA and `force` is not set.
        ValueError: a bad argument, named.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if days < 1:
        raise ValueError(f"--days must be >= 1, got {days}")
    if not listen.startswith("tls/"):
        raise ValueError(f"--listen {listen!r}: the secure router listens on a tls/ endpoint")
    folder = Path(folder)
    if (folder / "ca.pem").exists() and not force:
        raise FileExistsError(
            f"{folder / 'ca.pem'} exists: this folder already holds a CA (--force replaces "
            "every file, and certificates of the old CA stop working)"
        )
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)
    pem = serialization.Encoding.PEM

    def key_bytes(key: Any) -> bytes:
        return key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())

    def name(cn: str) -> Any:
        return x509.Name(
            [x509.NameAttribute(NameOID.ORGANIZATION_NAME, "risnoma"), x509.NameAttribute(NameOID.COMMON_NAME, cn)]
        )

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = name("risnoma CA")
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    written = [folder / "ca.pem", folder / "ca.key"]
    written[0].write_bytes(ca.public_bytes(pem))
    _write_private(written[1], key_bytes(ca_key))
    alt = x509.SubjectAlternativeName(_names(list(hosts or [])))
    usage = x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])
    for identity in IDENTITIES:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(name(identity))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(alt, critical=False)
            .add_extension(usage, critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        (folder / f"{identity}.pem").write_bytes(cert.public_bytes(pem))
        _write_private(folder / f"{identity}.key", key_bytes(key))
        written += [folder / f"{identity}.pem", folder / f"{identity}.key"]
    router = folder / "router.json5"
    router.write_text(json.dumps(router_config(folder, [listen]), indent=2) + "\n")
    written.append(router)
    return written


def identity_files(folder: Path, identity: str) -> dict[str, str]:
    """The CA, certificate and key of `identity` in a `risnoma secure init` folder.

    Raises:
        ValueError: naming the folder and the missing file, or an unknown identity.
    """
    if identity not in IDENTITIES:
        raise ValueError(f"no certificate for {identity!r} in a secure folder: one of {', '.join(IDENTITIES)}")
    files = {
        "root_ca": Path(folder) / "ca.pem",
        "cert": Path(folder) / f"{identity}.pem",
        "key": Path(folder) / f"{identity}.key",
    }
    for path in files.values():
        if not path.is_file():
            raise ValueError(f"--secure {folder}: {path.name} is missing (made by `risnoma secure init {folder}`?)")
    return {k: str(v) for k, v in files.items()}


def tls_endpoints(endpoints: list[str]) -> list[str]:
    """tcp/ endpoints as tls/ ones (the same host and port); others unchanged."""
    return ["tls/" + e[4:] if e.startswith("tcp/") else e for e in endpoints]


__all__ = [
    "IDENTITIES",
    "ROLES",
    "READ_ALL",
    "access_control",
    "identity_files",
    "init",
    "router_config",
    "rules_for",
    "tls_endpoints",
]
