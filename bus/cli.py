"""Command-line entry points of the bus: `risnoma router | record | inspect | play`."""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
from pathlib import Path
from typing import Annotated

import tyro

from risnoma.bus.net.session import BusConfig, BusConnectError

log = logging.getLogger("bus.cli")
_FLAT = (tyro.conf.OmitArgPrefixes,)


def router_main(argv: list[str]) -> int:
    """`risnoma router [--listen tcp/0.0.0.0:7447] ...`: run a router until SIGINT/SIGTERM."""
    from risnoma.bus.net.router import RouterConfig, run_router
    from risnoma.bus.role.process import STOP_DEADLINE_S, setup_process

    cfg = tyro.cli(RouterConfig, args=argv, prog="risnoma router", config=_FLAT)
    stop = setup_process("router", "0", threads=0, stop_deadline_s=STOP_DEADLINE_S["router"])
    try:
        return run_router(cfg, stop)
    except BusConnectError as exc:
        log.error("%s", exc)
        return 1
    except ValueError as exc:
        log.error("bad router options: %s", exc)
        return 2


@dataclasses.dataclass
class RecordArgs:
    """Capture every message of a run to an MCAP file (SIGINT/SIGTERM finish the file).
    Example: risnoma record --connect tcp/127.0.0.1:7447 --run myrun --out run.mcap"""

    out: Path = Path("run.mcap")
    """MCAP file to write."""
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)
    chunk_kib: int = 256
    """Close a chunk at this many KiB (a killed recorder loses at most one chunk)."""
    chunk_age_s: float = 1.0
    """Close a chunk after this many seconds even if small."""
    max_queue_mib: int = 256
    """Messages waiting to be written beyond this many MiB are dropped (and counted)."""
    duration_s: float = 0.0
    """Stop after this many seconds (0: until a signal)."""
    split_mib: int = 1024
    """Continue in run.2.mcap, run.3.mcap, ... once a part reaches this many MiB (bounds the
    writer's memory: it keeps an index entry per chunk until a part is finished)."""
    exclude: list[str] = dataclasses.field(default_factory=list)
    """Key expressions under the run's prefix to leave out, e.g. replay/batches/** (the replay's
    sample batches: most of a capture's bytes)."""
    min_free_mib: int = 64
    """Keep this much free on the capture's disk: below it the part is finished (a sound file) and
    recording pauses, dropping and counting, until space returns."""


def record_main(argv: list[str]) -> int:
    """`risnoma record [--connect ...] [--run NAME] --out run.mcap`."""
    from risnoma.bus.capture.record import Recorder
    from risnoma.bus.net.keys import Keys
    from risnoma.bus.net.session import open_session_or_log
    from risnoma.bus.role.core import Role
    from risnoma.bus.role.process import STOP_DEADLINE_S, setup_process

    args = tyro.cli(RecordArgs, args=argv, prog="risnoma record", config=_FLAT)
    stop = setup_process("recorder", args.bus.run, threads=0, stop_deadline_s=STOP_DEADLINE_S["recorder"])  # no torch
    session = open_session_or_log(args.bus, log, "recorder")
    if session is None:
        return 1
    keys = Keys(args.bus.run)
    with session, Role("recorder", "0", session, keys, metrics=False) as role:
        try:
            recorder = Recorder(
                session,
                keys,
                args.out,
                chunk_bytes=args.chunk_kib << 10,
                chunk_age_s=args.chunk_age_s,
                max_queue_bytes=args.max_queue_mib << 20,
                exclude=tuple(args.exclude),
                split_bytes=args.split_mib << 20,
                min_free_bytes=args.min_free_mib << 20,
            )
            recorder.start(subscribe=role.subscribe_everything, unsubscribe=role.undeclare)
        except ValueError as exc:
            log.error("%s", exc)
            return 2
        role.alive()  # after subscribing: "ready"
        stop.wait(args.duration_s if args.duration_s > 0 else None)
        recorder.stop()  # unsubscribes, writes what is queued, finishes the file
    return 0


@dataclasses.dataclass
class InspectArgs:
    """Summarise, decode or export an MCAP capture.
    Example: risnoma inspect run.mcap --topic 'risnoma/*/weights' --show 1"""

    path: tyro.conf.Positional[Path]
    """The MCAP file."""
    json: bool = False
    """Print the summary as JSON."""
    topic: str | None = None
    """Decode messages of this key (or key expression) instead of summarising."""
    show: int = 3
    """With --topic: how many messages to decode."""
    export: Path | None = None
    """Write metrics to CSV, JSON messages to .jsonl and tensors to .npz in this folder."""
    obs_dim: Annotated[
        int | None, tyro.conf.arg(help_behavior_hint="(default: shapes checked for consistency only)")
    ] = None
    """Validate against this observation size (with --nvec)."""
    nvec: tuple[int, ...] | None = None
    """Branch sizes to validate actions against (with --obs-dim)."""


def inspect_main(argv: list[str]) -> int:
    """`risnoma inspect run.mcap [--json] [--topic KEY --show N] [--export DIR]`."""
    from risnoma.bus.capture import inspect
    from risnoma.bus.capture.reading import check_patterns
    from risnoma.bus.wire.messages import RunDims

    args = tyro.cli(InspectArgs, args=argv, prog="risnoma inspect")
    if not args.path.is_file():
        print(f"risnoma inspect: no such file {args.path}", file=sys.stderr)
        return 2
    if (args.obs_dim is None) != (args.nvec is None):
        print(
            "risnoma inspect: --obs-dim and --nvec go together (the run's observation size and branch sizes)",
            file=sys.stderr,
        )
        return 2
    try:
        check_patterns([args.topic] if args.topic else [])
    except ValueError as exc:
        print(f"risnoma inspect: --topic {exc}", file=sys.stderr)
        return 2
    if args.topic:
        print(inspect.show(args.path, args.topic, args.show))
        return 0
    if args.export:
        files = inspect.export(args.path, args.export)
        print(f"wrote {len(files)} files to {args.export}")
        for file in files:
            print(f"  {file}")
        return 0
    with open(args.path, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            print(f"risnoma inspect: {args.path} is not an MCAP file (no MCAP magic at its start)", file=sys.stderr)
            return 2
    dims = RunDims(args.obs_dim, args.nvec) if args.obs_dim is not None and args.nvec is not None else None
    summary = inspect.summarise(args.path, dims)
    print(json.dumps(summary, indent=2) if args.json else inspect.format_summary(summary))
    # Scripts can rely on the exit status: 1 for a file the seeking reader cannot load, or messages
    # that fail validation (what was readable is summarised above either way).
    code = 0
    from mcap.reader import make_reader

    try:
        with open(args.path, "rb") as f:
            finished = make_reader(f).get_summary() is not None
    except Exception as exc:  # noqa: BLE001  (mcap raises several types on a cut file)
        finished, why = False, f"{type(exc).__name__}: {exc}"
    else:
        why = "no summary section"
    if not finished:
        print(f"risnoma inspect: {args.path} is not a finished MCAP file ({why}; cut short?)", file=sys.stderr)
        code = 1
    if summary.get("invalid"):
        print(f"risnoma inspect: {summary['invalid']} message(s) fail validation", file=sys.stderr)
        code = 1
    return code


@dataclasses.dataclass
class PlayArgs:
    """Publish an MCAP capture back onto Zenoh, like `ros2 bag play`.
    Example: risnoma play run.mcap --fast --connect tcp/127.0.0.1:7447"""

    path: tyro.conf.Positional[Path]
    """The MCAP file."""
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)
    rate: float = 1.0
    """Speed factor on the original timing."""
    fast: bool = False
    """Publish as fast as possible, ignoring the timing."""
    topics: Annotated[list[str], tyro.conf.arg(help_behavior_hint="(default: all)")] = dataclasses.field(
        default_factory=list
    )
    """Only these keys or key expressions."""
    to_run: str | None = None
    """Publish under risnoma/<to-run>/ instead of the captured run's prefix."""
    wait_s: float = 2.0
    """Wait up to this long for subscribers to match before publishing."""


def play_main(argv: list[str]) -> int:
    """`risnoma play run.mcap [--rate 1.0 | --fast] [--connect ...] [--topics ...]`."""
    from risnoma.bus.capture.play import play
    from risnoma.bus.capture.reading import check_patterns
    from risnoma.bus.net.session import open_session_or_log
    from risnoma.bus.role.process import setup_process

    args = tyro.cli(PlayArgs, args=argv, prog="risnoma play", config=_FLAT)
    stop = setup_process("play", args.bus.run, threads=0)  # bytes only: no torch
    if not args.path.is_file():
        log.error("no such file %s", args.path)
        return 2
    try:
        check_patterns(args.topics)
    except ValueError as exc:
        log.error("--topics: %s", exc)
        return 2
    session = open_session_or_log(args.bus, log, "player")
    if session is None:
        return 1
    with session:
        play(
            session,
            args.path,
            rate=args.rate,
            fast=args.fast,
            topics=args.topics,
            to_run=args.to_run,
            wait_s=args.wait_s,
            stop=stop,
        )
    return 0


@dataclasses.dataclass
class SecureInitArgs:
    """Write a CA, one certificate per role and a router config with mutual TLS and access rules
    (bus/net/secure.py); then run every process with --secure DIR. Example: risnoma secure init certs/"""

    folder: tyro.conf.Positional[Path]
    """Where to write ca.pem, <role>.pem, <role>.key and router.json5 (created 0700)."""
    host: list[str] = dataclasses.field(default_factory=list)
    """Names or addresses other hosts reach the router at (repeatable; localhost, 127.0.0.1 and
    this machine's name are always in its certificate)."""
    days: int = 365
    """Validity of the certificates."""
    listen: str = "tls/0.0.0.0:7447"
    """The router's listen endpoint written into router.json5."""
    force: bool = False
    """Replace an earlier init's files (the old CA's certificates stop working)."""


def secure_main(argv: list[str]) -> int:
    """`risnoma secure init DIR [--host H ...]`: certificates and the router's access rules."""
    from risnoma.bus.net.secure import IDENTITIES, init

    if not argv or argv[0] in ("-h", "--help"):
        print(
            "usage: risnoma secure init DIR [--host H ...] [--days N] [--listen tls/0.0.0.0:7447] [--force]\n"
            "  (risnoma secure init --help for the options)"
        )
        return 0 if argv else 2
    if argv[0] != "init":
        print(f"risnoma secure: unknown sub-command {argv[0]!r} (only `init`)", file=sys.stderr)
        return 2
    args = tyro.cli(SecureInitArgs, args=argv[1:], prog="risnoma secure init", config=_FLAT)
    try:
        written = init(args.folder, args.host, args.days, args.listen, args.force)
    except (FileExistsError, ValueError, OSError) as exc:
        print(f"risnoma secure init: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {len(written)} files to {args.folder}: ca.pem (+ ca.key: keep it off the hosts), certificates "
        f"for {', '.join(IDENTITIES)}, router.json5 (mutual TLS, default deny, rules from the key table).\n"
        f"  risnoma router --secure {args.folder}      (or: zenohd -c {args.folder}/router.json5)\n"
        f"  risnoma up --secure {args.folder}           (every role with its own certificate)\n"
        f"  risnoma actor --secure {args.folder} --connect tls/ROUTER:7447   (on another host: copy ca.pem, "
        "actor.pem, actor.key)"
    )
    return 0
