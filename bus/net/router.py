"""A router-mode Zenoh session every other process connects to (no standalone zenohd needed).

`--zenoh-config FILE` starts from any Zenoh JSON5 router config (the one `risnoma secure init`
writes, or one `zenohd -c FILE` runs); `--secure DIR` is `--zenoh-config DIR/router.json5`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
from pathlib import Path
from typing import Annotated

import tyro

from risnoma.bus.net.session import BusConfig, BusSecurity, make_zenoh_config, open_session

log = logging.getLogger(__name__)


@dataclasses.dataclass
class RouterConfig:
    """A Zenoh router every process of a run connects to. Example: risnoma router --listen tcp/0.0.0.0:7447"""

    listen: Annotated[
        list[str],
        tyro.conf.arg(help_behavior_hint="(default: tcp/0.0.0.0:7447, or the endpoints of --zenoh-config's file)"),
    ] = dataclasses.field(default_factory=list)
    """Endpoints to listen on (clients connect here). With --secure, tcp/ endpoints become tls/ ones."""
    zenoh_config: Annotated[
        Path | None,
        tyro.conf.arg(
            help_behavior_hint="(default: none; with --secure, DIR/router.json5: mutual TLS and the access rules)"
        ),
    ] = None
    """A Zenoh JSON5 config file to start from (mode router); the flags given here are written over it."""
    connect: Annotated[list[str], tyro.conf.arg(help_behavior_hint="(default: none, one router)")] = dataclasses.field(
        default_factory=list
    )
    """Other routers to connect to (a mesh across hosts)."""
    multicast_scouting: bool = False
    """Answer UDP multicast scouting (off: clients use explicit endpoints)."""
    shared_memory: bool = True
    """Allow shared memory between processes of this host."""
    security: BusSecurity = dataclasses.field(default_factory=BusSecurity)
    status_every_s: float = 30.0
    """Log the connected sessions this often (0: never)."""

    def base(self) -> Path | None:
        """The Zenoh config file this router starts from, if any."""
        if self.zenoh_config is not None:
            return self.zenoh_config
        return Path(self.security.secure) / "router.json5" if self.security.secure else None

    def bus(self) -> BusConfig:
        """The session configuration of the router itself."""
        listen = list(self.listen) or ([] if self.base() else ["tcp/0.0.0.0:7447"])
        return BusConfig(
            mode="router",
            connect=list(self.connect),
            listen=listen,
            multicast_scouting=self.multicast_scouting,
            shared_memory=self.shared_memory,
            security=self.security,
        )


def run_router(cfg: RouterConfig, stop: threading.Event) -> int:
    """Run a router session until ``stop`` is set; returns the exit status."""
    base = cfg.base()
    if base is not None and not base.is_file():
        raise ValueError(f"zenoh config {base}: no such file")
    listening = json.loads(make_zenoh_config(cfg.bus(), "router", base).get_json("listen/endpoints"))
    session = open_session(cfg.bus(), "router", base)
    try:
        log.info(
            "router %s listening on %s%s",
            session.info.zid(),
            json.dumps(listening),
            f" (config {base})" if base else "",
        )
        while not stop.wait(cfg.status_every_s if cfg.status_every_s > 0 else 3600.0):
            if cfg.status_every_s > 0:
                log.info(
                    "connected: %d routers, %d peers, %d transports",
                    len(session.info.routers_zid()),
                    len(session.info.peers_zid()),
                    len(session.info.transports()),
                )
    finally:
        session.close()
        log.info("router stopped")
    return 0
