"""Zenoh sessions for every role: one config builder, one opener that fails loudly.

``zenoh.open()`` happily returns a session that reached nobody, so :func:`open_session` waits
until the router or peer it was told to reach is connected, and otherwise raises
:class:`BusConnectError` naming the endpoints and the timeout.

Publish time: every session has ``timestamping/enabled`` on, so each put carries the sender's
HLC timestamp (``sample.timestamp``, Unix-epoch NTP64); the recorder stores it as MCAP
``publish_time``. No attachment is needed.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from pathlib import Path
from typing import Literal

import zenoh

from risnoma.bus.net.keys import Keys

log = logging.getLogger(__name__)
PASSWORD_ENV = "RISNOMA_BUS_PASSWORD"
"""The environment variable a password may come from (never a command-line flag: `ps` shows those)."""


class BusConnectError(RuntimeError):
    """The session could not reach the router or peers it was configured to connect to."""


@dataclasses.dataclass
class BusSecurity:
    """Zenoh's own TLS (for tls/ endpoints) and user/password authentication; `[bus.security]`."""

    secure: str | None = None
    """A folder made by `risnoma secure init`: mutual TLS with this process's role certificate
    (DIR/ca.pem, DIR/<role>.pem, DIR/<role>.key) under the router's access rules; tcp/ endpoints
    become tls/ ones."""
    root_ca: str | None = None
    """TLS: root CA certificate file used to verify the other side."""
    cert: str | None = None
    """TLS: this process's certificate file (listen and, with mTLS, connect)."""
    key: str | None = None
    """TLS: this process's private key file."""
    user: str | None = None
    """User name this session presents (user/password authentication)."""
    password_file: str | None = None
    """File whose first line is the password this session presents (or set RISNOMA_BUS_PASSWORD;
    never a flag: command lines are visible to every user of the host)."""
    users_file: str | None = None
    """A router or listening peer: file of `user:password` lines it accepts (zenoh's dictionary
    file). Without it, sessions are not asked for credentials."""

    def password(self) -> str | None:
        """The password from `password_file`, else from $RISNOMA_BUS_PASSWORD, else None.

        Raises:
            ValueError: the file cannot be read or is empty.
        """
        if self.password_file:
            try:
                lines = Path(self.password_file).read_text().splitlines()
            except (OSError, UnicodeDecodeError) as exc:
                raise ValueError(f"security.password_file: {self.password_file}: {exc}") from None
            if not lines or not lines[0].strip():
                raise ValueError(f"security.password_file: {self.password_file}: the first line is empty")
            return lines[0].strip()
        return os.environ.get(PASSWORD_ENV) or None

    def for_identity(self, identity: str) -> BusSecurity:
        """These options with `secure`'s CA, certificate and key for `identity` filled in (the
        explicit root_ca/cert/key win); unchanged without `secure`."""
        if not self.secure:
            return self
        from risnoma.bus.net.secure import identity_files

        files = identity_files(Path(self.secure), identity)
        return dataclasses.replace(
            self,
            root_ca=self.root_ca or files["root_ca"],
            cert=self.cert or files["cert"],
            key=self.key or files["key"],
        )

    def check(self, mode: str) -> None:
        """Raise ValueError naming the option when the combination cannot work or a file is missing."""
        if self.secure and not Path(self.secure).is_dir():
            raise ValueError(f"security.secure: {self.secure}: no such folder (make one with `risnoma secure init`)")
        for name in ("root_ca", "cert", "key", "users_file", "password_file"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise ValueError(f"security.{name}: {path}: no such file")
        if bool(self.cert) != bool(self.key):
            raise ValueError("TLS needs both cert and key")
        if bool(self.user) != bool(self.password()):
            raise ValueError(
                f"user/password authentication needs both a user and a password "
                f"(security.password_file or ${PASSWORD_ENV})"
            )
        if self.users_file:
            if mode == "client":
                raise ValueError("security.users_file is for a router or a listening peer, not a client")
            try:
                lines = Path(self.users_file).read_text().splitlines()
            except (OSError, UnicodeDecodeError) as exc:
                raise ValueError(f"security.users_file: {self.users_file}: {exc}") from None
            for n, line in enumerate(lines, 1):
                user, _, password = line.strip().partition(":")
                if line.strip() and not (user and password):
                    raise ValueError(f"security.users_file: {self.users_file}:{n}: expected user:password")
        elif mode == "router" and self.user:
            raise ValueError(
                "a router with user/password but no security.users_file refuses every session "
                "(zenoh checks what others present against the users file)"
            )

    def apply(self, conf: zenoh.Config) -> None:
        """Write these options into a zenoh.Config."""
        if self.root_ca:
            _set(conf, "transport/link/tls/root_ca_certificate", self.root_ca)
        if self.cert and self.key:
            for side in ("listen", "connect"):
                _set(conf, f"transport/link/tls/{side}_certificate", self.cert)
                _set(conf, f"transport/link/tls/{side}_private_key", self.key)
        if self.secure:
            _set(conf, "transport/link/tls/enable_mtls", True)
        if self.user:
            _set(conf, "transport/auth/usrpwd/user", self.user)
            _set(conf, "transport/auth/usrpwd/password", self.password())
        if self.users_file:
            _set(conf, "transport/auth/usrpwd/dictionary_file", self.users_file)

    @property
    def enabled(self) -> bool:
        return any(dataclasses.astuple(self)) or bool(os.environ.get(PASSWORD_ENV))


@dataclasses.dataclass
class BusConfig:
    """How a process joins the bus (the same for one machine or many: only endpoints differ)."""

    mode: Literal["client", "peer", "router"] = "client"
    """Zenoh mode: client (connects to a router), peer, or router."""
    connect: list[str] = dataclasses.field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    """Endpoints to connect to, e.g. tcp/10.0.0.5:7447 or tls/host:7447."""
    listen: list[str] = dataclasses.field(default_factory=list)
    """Endpoints to listen on (a router: tcp/0.0.0.0:7447)."""
    multicast_scouting: bool = False
    """Discover peers by UDP multicast (off: explicit endpoints only)."""
    shared_memory: bool = True
    """Use shared memory for large payloads between processes of one host."""
    security: BusSecurity = dataclasses.field(default_factory=BusSecurity)
    connect_timeout_s: float = 10.0
    """Give up with a clear error if the router/peers are not reached within this time."""
    run: str = "default"
    """Run name: every key lives under risnoma/<run>/."""


def _set(conf: zenoh.Config, key: str, value: object) -> None:
    conf.insert_json5(key, json.dumps(value))


def make_zenoh_config(cfg: BusConfig, identity: str = "observer", base: Path | None = None) -> zenoh.Config:
    """Build the ``zenoh.Config`` for a :class:`BusConfig`.

    Args:
        identity: whose certificate a `security.secure` folder gives this session (the role's
            name; "observer" for tools that only read).
        base: a Zenoh JSON5 config file to start from (a router's `--zenoh-config`); the options
            of `cfg` are written over it, endpoints only where `cfg` names some.
    """
    if cfg.mode not in ("client", "peer", "router"):
        raise ValueError(f"bad zenoh mode {cfg.mode!r}: use client, peer or router")
    security = cfg.security
    security.check(cfg.mode)
    security = security.for_identity(identity)
    connect, listen = list(cfg.connect), list(cfg.listen)
    if security.secure:
        from risnoma.bus.net.secure import tls_endpoints

        connect, listen = tls_endpoints(connect), tls_endpoints(listen)
    if base is not None:
        try:
            conf = zenoh.Config.from_file(str(base))
        except (zenoh.ZError, OSError) as exc:
            raise ValueError(f"zenoh config {base}: {exc}") from None
        mode = json.loads(conf.get_json("mode") or "null") or "peer"  # zenoh's default mode
        if mode != cfg.mode:
            raise ValueError(f"zenoh config {base}: mode is {mode!r}, this process runs as {cfg.mode!r}")
    else:
        conf = zenoh.Config()
        _set(conf, "mode", cfg.mode)
        _set(conf, "scouting/multicast/enabled", bool(cfg.multicast_scouting))
        _set(conf, "transport/shared_memory/enabled", bool(cfg.shared_memory))
    if base is None or connect:
        _set(conf, "connect/endpoints", connect)
    if base is None or listen:
        _set(conf, "listen/endpoints", listen)
    _set(conf, "timestamping/enabled", True)
    security.apply(conf)
    return conf


def _reached(session: zenoh.Session) -> bool:
    return bool(session.info.routers_zid() or session.info.peers_zid())


def open_session(cfg: BusConfig, identity: str = "observer", base: Path | None = None) -> zenoh.Session:
    """Open a session; for client/peer modes with connect endpoints, wait until one is reached.

    Args:
        identity, base: as for `make_zenoh_config`.

    Raises:
        BusConnectError: nothing answered at ``cfg.connect`` within ``cfg.connect_timeout_s``.
        ValueError: a bad option or file, named.
    """
    make_zenoh_config(cfg, identity, base)  # bad options fail here, before any waiting
    must_reach = cfg.mode in ("client", "peer") and bool(cfg.connect)
    deadline = time.monotonic() + cfg.connect_timeout_s
    where = ", ".join(cfg.connect)
    last_error = ""
    while True:
        try:
            session = zenoh.open(make_zenoh_config(cfg, identity, base))
        except zenoh.ZError as exc:  # client mode: no endpoint answered at all
            last_error = str(exc).split(" at ")[0]
            session = None
        if session is not None:
            while must_reach and not _reached(session) and time.monotonic() < deadline:
                time.sleep(0.05)
            if not must_reach or _reached(session):
                log.debug("zenoh %s session %s connected to %s", cfg.mode, session.info.zid(), where or "-")
                return session
            session.close()
            last_error = "connected to nothing"
        if time.monotonic() >= deadline:
            hint = (
                f" (or did it refuse this session's TLS certificate or credentials? identity {identity!r}; "
                "with a tls/ endpoint the router's certificate must name the host connected to: "
                "`risnoma secure init --host`)"
                if cfg.security.enabled or where.startswith("tls/")
                else ""
            )
            raise BusConnectError(
                f"could not reach a zenoh router or peer at {where} within "
                f"{cfg.connect_timeout_s:g} s ({last_error}); is `risnoma router` running "
                f"there?{hint}"
            )
        time.sleep(0.2)


def open_session_or_log(cfg: BusConfig, logger: logging.Logger, identity: str) -> zenoh.Session | None:
    """`open_session` as `identity` (the role), or None after logging the one-line reason (a role
    then exits with 1).

    A bad [bus] option (a missing certificate file, half a user/password pair) is logged and
    exits with status 2, like every other bad configuration.
    """
    try:
        return open_session(cfg, identity)
    except BusConnectError as exc:
        logger.error("%s", exc)
        return None
    except ValueError as exc:
        logger.error("bad [bus] configuration: %s", exc)
        raise SystemExit(2) from None


def declare_alive(session: zenoh.Session, keys: Keys, role: str, ident: str) -> zenoh.LivelinessToken:
    """Declare the liveliness token ``alive/<role>/<id>``; keep it referenced while the process lives."""
    return session.liveliness().declare_token(keys.alive(role, ident))


def sample_times(sample: zenoh.Sample) -> int | None:
    """The sender's timestamp of a sample in Unix nanoseconds, None if it carries none."""
    ts = sample.timestamp
    return None if ts is None else int(ts.get_time_as_ntp64().as_nanos())
