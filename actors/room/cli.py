"""`risnoma room rates | map | demo`: the simulator from the shell."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from risnoma.policy.room_config import SCHEMES, ConfigError, RoomConfig


def _default(words: str) -> object:
    """The help's default for a flag whose value, when not given, comes from --config or the room."""
    return tyro.conf.arg(help_behavior_hint=f"(default: {words})")


@dataclass
class RatesArgs:
    """Exact gains and rates of one room state (room.md sections 3-4).
    Example: risnoma room rates --positions "1.05,5.45;4.05,5.45;6.95,5.45" --phases 0,2,4,6 --powers 3,2,0"""

    positions: str
    """Robot positions 'x,y;x,y;x,y' in metres."""
    phases: str
    """Phase index per sub-surface, 'n,n,n,n' (0 .. 2^B0 - 1)."""
    powers: str
    """Power level per robot, 'n,n,n' (0 .. power_levels - 1: the room's a levels, 4 by default)."""
    order: str = "optimal"
    """Decoding order: optimal, fixed, random, or an explicit permutation 'i,j,k' (first decoded first)."""
    scheme: Annotated[str | None, _default("the config's, else RIS-NOMA")] = None
    """Scheme: one of RIS-NOMA, RIS-NOMA-2bit, RIS-NOMA-1bit, RIS-Random-NOMA, RIS-Fix-NOMA, RIS-OMA,
    Without-RIS-NOMA, Without-RIS-OMA."""
    elements: Annotated[int | None, _default("the config's, else 20")] = None
    """K: RIS elements."""
    phase_bits: Annotated[int | None, _default("the config's, else 3")] = None
    """B0: phase bits."""
    config: Path | None = None
    """A TOML room configuration to start from (flags above override it)."""
    json: bool = False
    """Print JSON instead of a table."""


@dataclass
class MapArgs:
    """A picture of the room: obstacles, AP, RIS, bands, blind zones and the best rate per cell.
    Example: risnoma room map --out room.png --scheme RIS-OMA"""

    out: Path = Path("room.png")
    """Output PNG."""
    scheme: Annotated[str | None, _default("the config's, else RIS-NOMA")] = None
    """Scheme: one of RIS-NOMA, RIS-NOMA-2bit, RIS-NOMA-1bit, RIS-Random-NOMA, RIS-Fix-NOMA, RIS-OMA,
    Without-RIS-NOMA, Without-RIS-OMA."""
    elements: Annotated[int | None, _default("the config's, else 20")] = None
    """K: RIS elements."""
    config: Path | None = None
    """A TOML room configuration to start from (flags above override it)."""


@dataclass
class DemoArgs:
    """Random and shortest-path episodes on the default room, with a readable summary.
    Example: risnoma room demo --episodes 2"""

    episodes: int = 4
    """Episodes per policy (the same endpoint sets for every policy)."""
    seed: int = 0
    """Seed of the endpoint sets."""
    policies: tuple[Literal["random", "shortest", "greedy"], ...] = ("random", "shortest")
    """Policies to compare."""
    config: Path | None = None
    """A TOML room configuration."""


def _load(config: Path | None, **flags: object) -> RoomConfig:
    """The room of `config` (else the defaults) with the flags the user gave (not None) on top."""
    scheme = flags.get("scheme")
    if scheme is not None and scheme not in SCHEMES:
        raise ConfigError(f"--scheme {scheme!r} is not one of {', '.join(SCHEMES)}")
    base = RoomConfig.from_toml(config) if config else RoomConfig()
    overrides = {k: v for k, v in flags.items() if v is not None}
    return base.replace(**overrides) if overrides else base


def _ints(text: str, what: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip() != ""]
    except ValueError:
        raise ValueError(f"--{what} must be comma-separated integers, got {text!r}") from None


def _positions(text: str) -> list[tuple[float, float]]:
    out = []
    for part in text.split(";"):
        xy = part.split(",")
        try:
            if len(xy) != 2:
                raise ValueError
            out.append((float(xy[0]), float(xy[1])))
        except ValueError:
            raise ValueError(f"--positions must be 'x,y;x,y;...', got {part!r} in {text!r}") from None
    return out


def rates_main(argv: list[str]) -> int:
    from rich.console import Console
    from rich.table import Table

    from risnoma.actors.room.rates import evaluate

    args = tyro.cli(RatesArgs, args=argv, prog="risnoma room rates")
    try:
        config = _load(args.config, scheme=args.scheme, elements=args.elements, phase_bits=args.phase_bits)
        positions = _positions(args.positions)
        order: str | list[int] = (
            args.order if args.order in ("optimal", "fixed", "random") else _ints(args.order, "order")
        )
        result = evaluate(config, positions, _ints(args.phases, "phases"), _ints(args.powers, "powers"), order)
    except ValueError as exc:
        print(f"risnoma room rates: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result.to_dict()))
        return 0
    table = Table(title=f"{config.scheme}, K = {config.elements}, B0 = {config.bits}, order {args.order}")
    for col in ("robot", "position (m)", "gain G_i", "rate (bit/s/Hz)", "decoded"):
        table.add_column(col, justify="right")
    for i, (pos, g, r) in enumerate(zip(positions, result.gains, result.rates, strict=True)):
        table.add_row(str(i), f"({pos[0]:.2f}, {pos[1]:.2f})", f"{g:.6e}", f"{r:.4f}", f"#{result.order.index(i) + 1}")
    console = Console()
    console.print(table)
    console.print(f"sum-rate [bold]{result.sum_rate:.4f}[/bold] bit/s/Hz; decoding order {result.order}")
    return 0


def map_main(argv: list[str]) -> int:
    from risnoma.actors.room.plots import room_map

    args = tyro.cli(MapArgs, args=argv, prog="risnoma room map")
    try:
        config = _load(args.config, scheme=args.scheme, elements=args.elements)
    except ValueError as exc:
        print(f"risnoma room map: {exc}", file=sys.stderr)
        return 2
    room_map(config, args.out)
    print(f"wrote {args.out}")
    return 0


def demo_main(argv: list[str]) -> int:
    from risnoma.actors.room.demo import demo

    args = tyro.cli(DemoArgs, args=argv, prog="risnoma room demo")
    try:
        config = _load(args.config)
    except ValueError as exc:
        print(f"risnoma room demo: {exc}", file=sys.stderr)
        return 2
    demo(config, args.episodes, args.seed, args.policies)
    return 0


SUBCOMMANDS = {"rates": rates_main, "map": map_main, "demo": demo_main}


def main(argv: list[str]) -> int:
    """`risnoma room <rates|map|demo> ...`."""
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in SUBCOMMANDS:
        known = ", ".join(SUBCOMMANDS)
        print(
            "usage: risnoma room {rates,map,demo} [options]\n\n"
            "  rates  exact gains and rates of one room state\n"
            "  map    a picture of the room and its best rate per cell\n"
            "  demo   random and shortest-path episodes with a summary"
        )
        if argv and argv[0] not in ("-h", "--help"):
            print(f"\nrisnoma room: unknown sub-command {argv[0]!r} (one of {known})", file=sys.stderr)
            return 2
        return 0
    return SUBCOMMANDS[argv[0]](argv[1:])
