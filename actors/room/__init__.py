"""The RIS-NOMA room simulator (shared/spec/room.md): geometry, channel, NOMA, the batched env."""
from __future__ import annotations

from actors.room.config import SCHEMES, ConfigError, RoomConfig
from actors.room.env import RoomEnv
from actors.room.geometry import MOVES, Geometry
from actors.room.model import RoomModel
from actors.room.rates import RateResult, RoomReference, evaluate

__all__ = ["RoomConfig", "ConfigError", "SCHEMES", "RoomEnv", "Geometry", "MOVES", "RoomModel",
           "RateResult", "RoomReference", "evaluate"]
