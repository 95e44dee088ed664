"""The RIS-NOMA room simulator (shared/spec/room.md): geometry, channel, NOMA, the batched env.

Names load on first use (PEP 562), so a process that needs only the room's configuration (the
replay, to learn the run's dimensions from the [room] table) imports `policy.room_config` alone,
not torch and the env.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "RoomEnv": "env",
    "Geometry": "geometry",
    "MOVES": "geometry",
    "RoomModel": "model",
    "RateResult": "rates",
    "RoomReference": "rates",
    "evaluate": "rates",
    "EpisodeReport": "episodes",
    "endpoint_sets": "episodes",
    "mean_report": "episodes",
    "run_episodes": "episodes",
    "POLICIES": "policies",
    "greedy_policy": "policies",
    "random_policy": "policies",
    "shortest_policy": "policies",
    "rate_aware_policy": "policies",
    "trajectory_upper_bound": "bound",
}
__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'risnoma.actors.room' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"risnoma.actors.room.{_WHERE[name]}"), name)
    globals()[name] = value
    return value
