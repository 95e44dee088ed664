"""The RIS-NOMA room simulator (shared/spec/room.md): geometry, channel, NOMA, the batched env."""
from __future__ import annotations

from actors.room.config import SCHEMES, ConfigError, RoomConfig
from actors.room.env import RoomEnv
from actors.room.geometry import MOVES, Geometry
from actors.room.model import RoomModel
from actors.room.rates import RateResult, RoomReference, evaluate

__all__ = ["RoomConfig", "ConfigError", "SCHEMES", "RoomEnv", "Geometry", "MOVES", "RoomModel",
           "RateResult", "RoomReference", "evaluate"]
from actors.room.episodes import EpisodeReport, endpoint_sets, mean_report, run_episodes  # noqa: E402
from actors.room.policies import POLICIES, greedy_policy, random_policy, shortest_policy  # noqa: E402

__all__ += ["EpisodeReport", "endpoint_sets", "mean_report", "run_episodes", "POLICIES", "greedy_policy",
            "random_policy", "shortest_policy"]
