"""Zenoh's TLS and user/password over a live loopback link: `risnoma router` as users start it.

Certificates are made here (a throw-away CA and a server certificate for localhost/127.0.0.1);
the router is the real `risnoma router` process, the clients are this process's sessions.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from risnoma.bus.net.session import BusConfig, BusConnectError, BusSecurity, open_session
from risnoma.bus.testing import free_port, stop_process

pytestmark = [pytest.mark.timeout(120), pytest.mark.xdist_group("processes")]


def _certificates(folder: Path) -> dict[str, str]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    valid = {
        "not_valid_before": now - datetime.timedelta(minutes=5),
        "not_valid_after": now + datetime.timedelta(days=1),
    }

    def cert(subject: str, issuer: str, key, signer, ca: bool, serial: int):  # type: ignore[no-untyped-def]
        b = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
            .issuer_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, issuer)]))
            .public_key(key.public_key())
            .serial_number(serial)
            .not_valid_before(valid["not_valid_before"])
            .not_valid_after(valid["not_valid_after"])
            .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True)
        )
        if not ca:
            b = b.add_extension(
                x509.SubjectAlternativeName(
                    [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
                ),
                critical=False,
            )
        return b.sign(signer, hashes.SHA256())

    ca_key, srv_key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    files = {"root_ca": folder / "ca.pem", "cert": folder / "router.pem", "key": folder / "router.key"}
    files["root_ca"].write_bytes(
        cert("risnoma test CA", "risnoma test CA", ca_key, ca_key, True, 1).public_bytes(serialization.Encoding.PEM)
    )
    files["cert"].write_bytes(
        cert("localhost", "risnoma test CA", srv_key, ca_key, False, 2).public_bytes(serialization.Encoding.PEM)
    )
    files["key"].write_bytes(
        srv_key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
    )
    return {k: str(v) for k, v in files.items()}


@pytest.fixture
def tls_router(tmp_path):  # type: ignore[no-untyped-def]
    """`risnoma router` on a tls/ endpoint that accepts user `alice` with password `secret`."""
    files = _certificates(tmp_path)
    users = tmp_path / "users.txt"
    users.write_text("alice:secret\nbob:hunter2\n")
    endpoint = f"tls/localhost:{free_port()}"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "risnoma.deploy.cli",
            "router",
            "--listen",
            endpoint,
            "--root-ca",
            files["root_ca"],
            "--cert",
            files["cert"],
            "--key",
            files["key"],
            "--users-file",
            str(users),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    yield endpoint, files["root_ca"]
    stop_process(proc, timeout=20)


def _client(
    endpoint: str, timeout: float = 3.0, password: str | None = None, folder: Path | None = None, **security: str
) -> BusConfig:
    """A client's options; a password goes through a file, as users give it (never a flag), written
    into `folder` (else beside the run's CA: the test's own temporary folder)."""
    if password is not None:
        fd, path = tempfile.mkstemp(prefix="password-", dir=folder or Path(security["root_ca"]).parent)
        os.write(fd, f"{password}\n".encode())
        os.close(fd)
        security["password_file"] = path
    return BusConfig(connect=[endpoint], connect_timeout_s=timeout, run="sec", security=BusSecurity(**security))


def test_tls_and_credentials_let_messages_through(tls_router) -> None:
    endpoint, ca = tls_router
    got: list[bytes] = []
    a = open_session(_client(endpoint, 60.0, root_ca=ca, user="alice", password="secret"))
    b = open_session(_client(endpoint, root_ca=ca, user="bob", password="hunter2"))
    try:
        sub = a.declare_subscriber("risnoma/sec/**", lambda s: got.append(s.payload.to_bytes()))
        time.sleep(0.5)
        b.put("risnoma/sec/x", b"over tls")
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
        assert got == [b"over tls"]
        sub.undeclare()
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize(
    "security",
    [
        {"user": "alice", "password": "secret"},  # no CA: cannot verify the router
        {"root_ca": "CA", "user": "alice", "password": "wrong"},  # wrong password
        {"root_ca": "CA", "user": "mallory", "password": "secret"},  # unknown user
        {"root_ca": "CA"},  # no credentials
    ],
    ids=["no-ca", "wrong-password", "unknown-user", "no-credentials"],
)
def test_router_refuses_what_it_should(tls_router, security) -> None:
    endpoint, ca = tls_router
    open_session(_client(endpoint, 60.0, root_ca=ca, user="alice", password="secret")).close()  # the router is up
    security = {k: (ca if v == "CA" else v) for k, v in security.items()}
    with pytest.raises(BusConnectError, match="refuse this session's TLS certificate or credentials"):
        open_session(_client(endpoint, 1.5, folder=Path(ca).parent, **security))  # refused: tries until then


def test_bad_security_options_name_what_is_wrong(tmp_path) -> None:
    def router(*flags: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "risnoma.deploy.cli", "router", "--listen", f"tcp/127.0.0.1:{free_port()}", *flags],
            capture_output=True,
            text=True,
            timeout=60,
        )

    secret = tmp_path / "pw"
    secret.write_text("p\n")
    proc = router("--user", "u", "--password-file", str(secret))
    assert proc.returncode == 2 and "refuses every session" in proc.stderr, proc.stderr
    proc = router("--password", "p")  # a password on the command line is not an option
    assert proc.returncode == 2 and "--password" in proc.stderr, proc.stderr
    proc = router("--root-ca", str(tmp_path / "missing.pem"))
    assert proc.returncode == 2 and "security.root_ca" in proc.stderr and "missing.pem" in proc.stderr, proc.stderr
    bad = tmp_path / "users.txt"
    bad.write_text("alice:secret\nnocolon\n")
    proc = router("--users-file", str(bad))
    assert proc.returncode == 2 and "users.txt:2: expected user:password" in proc.stderr, proc.stderr
    with pytest.raises(ValueError, match="users_file is for a router"):
        open_session(BusConfig(security=BusSecurity(users_file=str(bad))))


def test_a_password_comes_from_a_file_or_the_environment(tmp_path, monkeypatch) -> None:
    empty = tmp_path / "empty"
    empty.write_text("\n")
    with pytest.raises(ValueError, match="the first line is empty"):
        BusSecurity(user="alice", password_file=str(empty)).check("client")
    monkeypatch.delenv("RISNOMA_BUS_PASSWORD", raising=False)
    with pytest.raises(ValueError, match="RISNOMA_BUS_PASSWORD"):
        BusSecurity(user="alice").check("client")
    monkeypatch.setenv("RISNOMA_BUS_PASSWORD", "from-env")
    assert BusSecurity(user="alice").password() == "from-env"
