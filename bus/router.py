"""A router-mode Zenoh session every other process connects to (no standalone zenohd needed)."""
from __future__ import annotations

import dataclasses
import logging
import threading

from risnoma.bus.session import BusConfig, BusSecurity, open_session

log = logging.getLogger(__name__)


@dataclasses.dataclass
class RouterConfig:
    """A Zenoh router every process of a run connects to. Example: risnoma router --listen tcp/0.0.0.0:7447"""

    listen: list[str] = dataclasses.field(default_factory=lambda: ["tcp/0.0.0.0:7447"])
    """Endpoints to listen on (clients connect here)."""
    connect: list[str] = dataclasses.field(default_factory=list)
    """Other routers to connect to (a mesh across hosts); empty for one router."""
    multicast_scouting: bool = False
    """Answer UDP multicast scouting (off: clients use explicit endpoints)."""
    shared_memory: bool = True
    """Allow shared memory between processes of this host."""
    security: BusSecurity = dataclasses.field(default_factory=BusSecurity)
    status_every_s: float = 30.0
    """Log the connected sessions this often (0: never)."""

    def bus(self) -> BusConfig:
        """The session configuration of the router itself."""
        return BusConfig(mode="router", connect=list(self.connect), listen=list(self.listen),
                         multicast_scouting=self.multicast_scouting, shared_memory=self.shared_memory,
                         security=self.security)


def run_router(cfg: RouterConfig, stop: threading.Event) -> int:
    """Run a router session until ``stop`` is set; returns the exit status."""
    session = open_session(cfg.bus())
    try:
        log.info("router %s listening on %s", session.info.zid(), ", ".join(cfg.listen))
        while not stop.wait(cfg.status_every_s if cfg.status_every_s > 0 else 3600.0):
            if cfg.status_every_s > 0:
                log.info("connected: %d routers, %d peers, %d transports", len(session.info.routers_zid()),
                         len(session.info.peers_zid()), len(session.info.transports()))
    finally:
        session.close()
        log.info("router stopped")
    return 0
