"""`risnoma up`'s settings: its flags (`UpConfig`), the command line that launches it
(`up_command`, for benchmarks, tests and the reproduction) and the check of the system
configuration's role tables before any process starts (`check_tables`). No torch."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import tyro

from risnoma.bus.role.options import read_toml

DEFAULT_CONFIG = Path(__file__).with_name("local.toml")


def up_command(config: Path, run: str, out: Path, *flags: str, port: int = 0) -> list[str]:
    """The command line of `risnoma up` on `config` with this interpreter, its run folder `out`, on
    a free port unless `port` (what benchmarks and system tests launch)."""
    return [
        sys.executable,
        "-m",
        "risnoma.deploy.cli",
        "up",
        "--config",
        str(config),
        "--run",
        run,
        "--out",
        str(out),
        "--port",
        str(port),
        *flags,
    ]


@dataclass
class UpConfig:
    """Start the whole system on this machine (router, replay, learner, predictor, actors, recorder).
    Example: risnoma up --actors 2 --minutes 5 --capture run.mcap"""

    config: Path = DEFAULT_CONFIG
    """System configuration TOML given to every role ([bus], [room], [actor], [replay], [learner], ...)."""
    actors: int = 2
    """Number of actor processes."""
    updates: int = 0
    """Budget in learner updates, counted from when every actor is producing (0: use --minutes)."""
    minutes: float = 3.0
    """Budget in wall-clock minutes from when every actor is producing (when --updates is 0)."""
    capture: Path | None = None
    """Record every message of the run to this MCAP file."""
    capture_exclude: list[str] = field(default_factory=list)
    """Keys the capture leaves out, under the run's prefix: e.g. replay/batches/** (the replay's
    sample batches, most of a capture's bytes)."""
    out: Annotated[Path | None, tyro.conf.arg(help_behavior_hint="(default: runs/<run name>)")] = None
    """Run folder."""
    run: Annotated[str, tyro.conf.arg(help_behavior_hint="(default: up-<date>-<time>)")] = ""
    """Run name, the key prefix risnoma/<run>/."""
    port: int = 7447
    """TCP port of the router on 127.0.0.1 (0: any free port)."""
    predictor: bool = True
    """Start the LSTM-ARIMA predictor (actors draw endpoints uniformly until it publishes)."""
    predictor_flags: str = ""
    """Extra flags for `risnoma predictor`, e.g. "--n 30 --epochs 20" (a quicker fit)."""
    envs: int = 0
    """Rooms per actor (0: the [actor] table's value)."""
    actor_nice: int = 10
    """CPU niceness of actors: the learner and replay get the cores first, actors use the rest."""
    actor_idle: bool = True
    """Run actors under SCHED_IDLE as well: only on CPU time no other process wants, so the learner
    keeps its core (niceness alone still lets actors preempt it)."""
    startup_timeout_s: float = 120.0
    """How long each role may take to come up (torch imports are slow on a busy machine)."""
    fork: bool = True
    """Fork replay, learner, actors and predictor from one process that imported torch and their
    modules once (shared pages: less memory per role, bench/results/role_memory.txt; no imports at each
    start); --no-fork: each role starts its own interpreter."""
    view: bool = True
    """Show the live view (a line every few seconds when the output is not a terminal)."""
    ray: str | None = None
    """Place replay, learner, predictor and actors on a Ray cluster: its address (host:port) or
    auto (a running cluster, else a local one on 127.0.0.1); router and recorder stay here. Needs pip install
    'risnoma[ray]' (deploy/ray_placement.py)."""
    ray_actor_resource: str | None = None
    """With --ray: place actors only on nodes offering this custom resource (one unit each), e.g.
    the nodes started with ray start --resources '{"actor_host": 8}'."""
    router_host: Annotated[
        str, tyro.conf.arg(help_behavior_hint="(default: 127.0.0.1; with --ray, this node's address in the cluster)")
    ] = ""
    """Address the router listens on and every role connects to."""
    secure: Path | None = None
    """A folder made by `risnoma secure init`: the router runs with mutual TLS and its access rules,
    every role with its own certificate (tls/ endpoints)."""


def check_tables(path: Path) -> None:
    """Build every role's settings from their tables in the configuration file at `path` ([room],
    [actor], [learner], [replay]: what the roles would refuse at their start, one after another);
    a bad value raises ConfigFileError naming the file, the table and the field. No torch."""
    from risnoma.actors.config import ActorConfig
    from risnoma.bus.role.options import ConfigFileError, from_table
    from risnoma.policy.config import LearnerConfig
    from risnoma.policy.room_config import RoomConfig
    from risnoma.replay.config import ReplayConfig

    data = read_toml(path)
    tables: dict[str, type] = {
        "room": RoomConfig,
        "actor": ActorConfig,
        "learner": LearnerConfig,
        "replay": ReplayConfig,
    }
    built: dict[str, Any] = {}
    for section, cls in tables.items():
        try:
            built[section] = from_table(cls, data.get(section, {}), section)
        except ValueError as exc:  # RoomConfig's ConfigError names room.<field>; from_table's, [section]
            raise ConfigFileError(f"{path}: {exc}") from None
    try:
        built["learner"].check_room(built["room"].observation)
    except ValueError as exc:
        raise ConfigFileError(f"{path}: {exc}") from None


__all__ = ["DEFAULT_CONFIG", "UpConfig", "check_tables", "up_command"]
