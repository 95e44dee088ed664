"""The room's configuration: every default of `shared/spec/room.md`, in one typed dataclass.

Loadable from TOML (`RoomConfig.from_toml(path)`, the fields at top level or under `[room]`);
every field's comment is its `--help` text. `validate()` runs at construction and names the
field that is wrong.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np

# (x0, x1, y0, y1, height) in metres; room.md section 1.
DEFAULT_OBSTACLES: tuple[tuple[float, float, float, float, float], ...] = (
    (1.0, 2.0, 1.5, 2.5, 3.0),
    (1.0, 2.0, 3.5, 4.5, 3.0),
    (6.0, 7.0, 1.5, 2.5, 3.0),
    (6.0, 7.0, 3.5, 4.5, 3.0),
    (2.0, 3.0, 2.5, 3.5, 1.0),
    (5.0, 6.0, 2.5, 3.5, 1.0),
    (3.25, 4.75, 2.25, 3.75, 1.0),
)

# scheme -> (ris, phases, access, bits override); room.md section 5.
SCHEMES: dict[str, tuple[bool, str, str, int | None]] = {
    "RIS-NOMA": (True, "learned", "noma", None),
    "RIS-NOMA-2bit": (True, "learned", "noma", 2),
    "RIS-NOMA-1bit": (True, "learned", "noma", 1),
    "RIS-Random-NOMA": (True, "random", "noma", None),
    "RIS-Fix-NOMA": (True, "fixed", "noma", None),
    "RIS-OMA": (True, "learned", "oma", None),
    "Without-RIS-NOMA": (False, "fixed", "noma", None),
    "Without-RIS-OMA": (False, "fixed", "oma", None),
}

# What the agent can observe (room.md section 7; `RoomConfig.observation`).
OBSERVATIONS = ("base", "routing", "channel", "plan")

Band = tuple[tuple[float, float], tuple[float, float]]


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field."""


@dataclass
class RoomConfig:
    """The simulated room, its channel, NOMA and the episode rules (room.md)."""

    room_x: float = 8.0
    """Room length along x, m."""
    room_y: float = 6.0
    """Room width along y, m."""
    ceiling: float = 3.0
    """Ceiling height, m (the RIS hangs here)."""
    cell: float = 0.1
    """Side of a floor cell, m; robots stand at cell centres."""
    obstacles: tuple[tuple[float, float, float, float, float], ...] = DEFAULT_OBSTACLES
    """Obstacle boxes standing on the floor: (x0, x1, y0, y1, height), m."""
    ap: tuple[float, float, float] = (0.0, 0.0, 2.0)
    """Access point antenna position (x, y, z), m."""
    ris: tuple[float, float, float] = (4.0, 3.0, 3.0)
    """RIS centre (x, y, z), m."""
    elements: int = 20
    """K: number of RIS elements."""
    sub_elements: int = 5
    """K_sub: elements per sub-surface (co-phased); M = K / K_sub phase branches."""
    phase_bits: int = 3
    """B0: phase resolution in bits (the -2bit/-1bit schemes override it)."""
    robots: int = 3
    """X: number of robots."""
    robot_height: float = 0.5
    """Robot antenna height, m (below every obstacle)."""
    carrier_hz: float = 5e9
    """Carrier frequency, Hz."""
    path_loss_db: float = -30.0
    """C: path loss at 1 m, dB."""
    gamma_ap_robot: float = 3.5
    """Path-loss exponent of AP-robot links."""
    gamma_ris_robot: float = 2.8
    """Path-loss exponent of RIS-robot links."""
    gamma_ap_ris: float = 2.2
    """Path-loss exponent of the AP-RIS link."""
    rician_open: float = 10.0
    """Rician factor (linear) of an unblocked link."""
    blockage_loss_db: float = 20.0
    """Extra loss of a blocked link, dB (its Rician factor is 0)."""
    fading: Literal["mean", "sampled"] = "mean"
    """Channel model: expected gains, or seeded NLOS draws each step."""
    power_dbm: float = 10.0
    """P: total AP transmit power, dBm."""
    power_levels: int = 4
    """a: power levels per robot; p_i = P (n_i + 1) / sum_j (n_j + 1)."""
    noise_dbw: float = -75.0
    """sigma^2: noise power, dBW."""
    order: Literal["optimal", "fixed", "random"] = "optimal"
    """NOMA decoding order: exhaustive optimum, robot index order, or a fresh random permutation."""
    qos: float = 0.05
    """R_bar: per-robot QoS rate, bit/s/Hz."""
    scheme: str = "RIS-NOMA"
    """Scheme of room.md section 5 (RIS or not, learned/random/fixed phases, NOMA or OMA)."""
    start_band: Band = ((1.0, 7.0), (5.0, 6.0))
    """Initial cells: x in [x0, x1], y in [y0, y1) (cell centres), m."""
    goal_band: Band = ((1.1, 6.9), (0.0, 1.0))
    """Final cells: x in [x0, x1], y in (y0, y1] (cell centres), m."""
    min_separation: int = 2
    """Robots at least this many cells apart (Chebyshev) at both ends."""
    endpoints: tuple[tuple[float, float, float, float], ...] | None = None
    """Fixed endpoints, one (x0, y0, x1, y1) per robot, m; None draws them uniformly."""
    horizon_slack: float = 0.25
    """N = D + ceil(slack * D), D the largest geodesic start-goal distance in cells."""
    reserve_steps: int = 2
    """Move masks keep this many spare steps while any move can (0: exactly room.md's rule)."""
    make_way: bool = True
    """A robot within `reserve_steps` of being late (and still able to arrive after waiting a step)
    whose every way closer to its goal is held by another robot makes the holder move off (the
    holder's stay is masked); False: per-robot masks."""
    late_heads_home: bool = True
    """A robot that can no longer arrive by step N takes the moves that bring it closest to its goal;
    False: room.md's rule alone, under which no move is allowed and it stays where it is to the end."""
    reward: Literal["sum_rate", "paper"] = "sum_rate"
    """Reward: the step's sum-rate with penalties, or the paper's eq. (17) difference."""
    refused_penalty: float = 10.0
    """Penalty per refused move (and for a refused all-stay step)."""
    qos_penalty: float = 10.0
    """Weight of sum_i max(0, R_bar - R_i) in the reward."""
    observation: Literal["base", "routing", "channel", "plan"] = "base"
    """What the agent observes (room.md section 7): base (positions, goals, steps left / N, phases,
    powers, rates: 6X + M + 1), routing (base + each robot's slack and the absolute steps left:
    + X + 1), channel (routing + for every robot's 5 moves the entered cell's single-robot
    capacity, the RIS's share of its LOS amplitude and the cos, sin of each sub-surface's aligning
    phase: + 5X (2M + 2)), plan (channel + for every robot's 5 moves how far its rate-to-go is below
    its best move's: the entered cell's single-robot capacity plus the most such rate it can still
    collect from there and be at its goal by step N less `reserve_steps`, the rate-aware planner's
    programme, minus the best move's, / 10, floored at -1: + 5X, before the channel block)."""

    def __post_init__(self) -> None:
        # floats of whatever numbers a file gave; validate() checks each row's length next
        self.obstacles = tuple(
            cast("tuple[float, float, float, float, float]", tuple(map(float, b))) for b in self.obstacles
        )
        if self.endpoints is not None:
            self.endpoints = tuple(
                cast("tuple[float, float, float, float]", tuple(map(float, e))) for e in self.endpoints
            )
        self.validate()

    # ---- derived quantities -------------------------------------------------------------
    @property
    def ris_enabled(self) -> bool:
        return SCHEMES[self.scheme][0]

    @property
    def phase_mode(self) -> str:
        """'learned', 'random' or 'fixed'."""
        return SCHEMES[self.scheme][1]

    @property
    def access(self) -> str:
        """'noma' or 'oma'."""
        return SCHEMES[self.scheme][2]

    @property
    def bits(self) -> int:
        """Phase bits in effect (the scheme may override `phase_bits`)."""
        override = SCHEMES[self.scheme][3]
        return self.phase_bits if override is None else override

    @property
    def n_sub(self) -> int:
        """M: number of sub-surfaces (phase branches)."""
        return self.elements // self.sub_elements

    @property
    def n_phases(self) -> int:
        return 2**self.bits

    @property
    def nvec(self) -> tuple[int, ...]:
        """Branch sizes in action order: M phase, X move, X power branches (room.md section 7)."""
        return (self.n_phases,) * self.n_sub + (5,) * self.robots + (self.power_levels,) * self.robots

    @property
    def obs_dim(self) -> int:
        """6X + M + 1 (base), + X + 1 (routing), + 5X (2M + 2) (channel)."""
        return observation_dim(self.observation, self.robots, self.n_sub)

    @property
    def grid(self) -> tuple[int, int]:
        """(nx, ny) cells."""
        return round(self.room_x / self.cell), round(self.room_y / self.cell)

    @property
    def cells(self) -> tuple[int, int, int]:
        """(robots X, cells along x, cells along y): what a network's cell embedding indexes."""
        return (self.robots, *self.grid)

    @property
    def wavelength(self) -> float:
        return 299_792_458.0 / self.carrier_hz

    @property
    def power_w(self) -> float:
        return 10 ** (self.power_dbm / 10) / 1000.0

    @property
    def noise_w(self) -> float:
        return 10 ** (self.noise_dbw / 10)

    # ---- validation and loading -------------------------------------------------------
    def validate(self) -> None:
        """Raise ConfigError naming the first invalid field."""
        positive = (
            "room_x",
            "room_y",
            "ceiling",
            "cell",
            "elements",
            "sub_elements",
            "phase_bits",
            "robots",
            "robot_height",
            "carrier_hz",
            "power_levels",
            "min_separation",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"room.{name} must be positive, got {getattr(self, name)!r}")
        for name in ("qos", "horizon_slack", "reserve_steps", "blockage_loss_db", "refused_penalty", "qos_penalty"):
            if getattr(self, name) < 0:
                raise ConfigError(f"room.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("make_way", "late_heads_home"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"room.{name} must be true or false, got {getattr(self, name)!r}")
        if self.elements % self.sub_elements:
            raise ConfigError(
                f"room.elements ({self.elements}) must be a multiple of room.sub_elements ({self.sub_elements})"
            )
        if self.robots > 6:
            raise ConfigError(f"room.robots must be <= 6 (exhaustive NOMA order search), got {self.robots}")
        if self.scheme not in SCHEMES:
            raise ConfigError(f"room.scheme {self.scheme!r} is not one of {', '.join(SCHEMES)}")
        for name, allowed in (
            ("fading", ("mean", "sampled")),
            ("order", ("optimal", "fixed", "random")),
            ("reward", ("sum_rate", "paper")),
            ("observation", OBSERVATIONS),
        ):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"room.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("room_x", "room_y"):
            n = getattr(self, name) / self.cell
            if abs(n - round(n)) > 1e-6:
                raise ConfigError(f"room.{name} ({getattr(self, name)}) must be a multiple of room.cell ({self.cell})")
        if self.robot_height >= self.ceiling:
            raise ConfigError("room.robot_height must be below room.ceiling")
        for i, box in enumerate(self.obstacles):
            if len(box) != 5 or box[0] >= box[1] or box[2] >= box[3] or box[4] <= 0:
                raise ConfigError(f"room.obstacles[{i}] must be (x0 < x1, y0 < y1, height > 0), got {box}")
        for name in ("start_band", "goal_band"):
            (x0, x1), (y0, y1) = getattr(self, name)
            if not (0 <= x0 < x1 <= self.room_x and 0 <= y0 < y1 <= self.room_y):
                raise ConfigError(f"room.{name} {getattr(self, name)} must lie inside the room")
        if self.endpoints is not None:
            self._validate_endpoints()

    def _validate_endpoints(self) -> None:
        assert self.endpoints is not None
        if len(self.endpoints) != self.robots:
            raise ConfigError(
                f"room.endpoints must hold {self.robots} (x0, y0, x1, y1) rows, got {len(self.endpoints)}"
            )
        for i, e in enumerate(self.endpoints):
            if len(e) != 4:
                raise ConfigError(f"room.endpoints[{i}] must be (x0, y0, x1, y1), got {e}")
            if not in_band(self.start_band, e[0], e[1], closed_top=False):
                raise ConfigError(f"room.endpoints[{i}] start ({e[0]}, {e[1]}) is outside start_band {self.start_band}")
            if not in_band(self.goal_band, e[2], e[3], closed_top=True):
                raise ConfigError(f"room.endpoints[{i}] goal ({e[2]}, {e[3]}) is outside goal_band {self.goal_band}")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RoomConfig:
        """Build from a mapping (TOML table); unknown keys are an error naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"unknown room field(s): {', '.join(unknown)}")
        tuples = {"obstacles", "ap", "ris", "start_band", "goal_band", "endpoints"}
        kwargs: dict[str, Any] = {k: (_tuplify(v) if k in tuples and v is not None else v) for k, v in data.items()}
        return cls(**kwargs)

    @classmethod
    def from_toml(cls, path: str | Path) -> RoomConfig:
        """Load from a TOML file: fields at top level or under a `[room]` table."""
        try:
            data = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{path}: {exc}") from exc
        return cls.from_dict(data.get("room", data))

    def replace(self, **changes: Any) -> RoomConfig:
        return dataclasses.replace(self, **changes)

    def cell_centres(self) -> np.ndarray:
        """(nx, ny, 2) centres in metres: cell [ix, iy] at ((ix + 0.5) cell, (iy + 0.5) cell)."""
        ix, iy = np.meshgrid(np.arange(self.grid[0]), np.arange(self.grid[1]), indexing="ij")
        return np.stack([(ix + 0.5) * self.cell, (iy + 0.5) * self.cell], axis=-1)

    def free_cells(self) -> np.ndarray:
        """(nx, ny) bool: the cells a robot may stand in (a cell whose centre lies inside or on the
        boundary of an obstacle's footprint is not free)."""
        xy = self.cell_centres()
        free = np.ones(self.grid, dtype=bool)
        for x0, x1, y0, y1, _ in self.obstacles:
            inside = (xy[..., 0] >= x0 - 1e-9) & (xy[..., 0] <= x1 + 1e-9)
            inside &= (xy[..., 1] >= y0 - 1e-9) & (xy[..., 1] <= y1 + 1e-9)
            free &= ~inside
        return free


def in_band(band: Band, x: float, y: float, closed_top: bool, eps: float = 1e-9) -> bool:
    """The start band is [x0,x1] x [y0,y1); the goal band is [x0,x1] x (y0,y1]."""
    (x0, x1), (y0, y1) = band
    if not (x0 - eps <= x <= x1 + eps):
        return False
    if closed_top:
        return y0 + eps < y <= y1 + eps
    return y0 - eps <= y < y1 - eps


def observation_dim(observation: str, robots: int, n_sub: int) -> int:
    """Length of the observation `observation` names (room.md section 7): 6X + M + 1 (base),
    + X + 1 (routing), + 5X (2M + 2) (channel: its last entries, robot by robot, move by move),
    + 5X (plan: each move's rate-to-go below the best move's, just before the channel block)."""
    dim = 6 * robots + n_sub + 1
    if observation != "base":
        dim += robots + 1
    if observation in ("channel", "plan"):
        dim += 5 * robots * move_feature_width(n_sub)
    if observation == "plan":
        dim += 5 * robots
    return dim


def move_feature_width(n_sub: int) -> int:
    """The channel observation's features of one move's entered cell: capacity, the RIS's share and
    cos, sin of each of the M sub-surfaces' aligning phase (2M + 2)."""
    return 2 * n_sub + 2


def _tuplify(value: object) -> object:
    if isinstance(value, (list, tuple)):
        return tuple(_tuplify(v) for v in value)
    return value


def horizon(max_distance: int, slack: float) -> int:
    """N = D + ceil(slack * D) (room.md section 6)."""
    return max_distance + math.ceil(slack * max_distance)


__all__ = [
    "RoomConfig",
    "ConfigError",
    "SCHEMES",
    "DEFAULT_OBSTACLES",
    "in_band",
    "horizon",
    "observation_dim",
    "move_feature_width",
    "OBSERVATIONS",
]
