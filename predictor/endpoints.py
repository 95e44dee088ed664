"""From a fitted model to an ``Endpoints`` message, and from the message to tensors for actors.

``make_endpoints`` snaps the model's N candidate missions to the room and packs them with the
model's report. ``endpoints_to_tensordict`` is what an actor (or the evaluator) calls on a decoded
``bus.wire.messages.Endpoints``: it depends on ``bus`` and torch only.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from risnoma.bus.wire.messages import Endpoints

if TYPE_CHECKING:
    from tensordict import TensorDict


def _json_safe(value: Any) -> Any:
    """Report values as plain JSON: numpy scalars to Python, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def make_endpoints(sets: np.ndarray, report: dict[str, Any]) -> Endpoints:
    """Pack snapped (S, X, 4) endpoint sets in metres and a report into an ``Endpoints`` message."""
    sets = np.asarray(sets, dtype=np.float64)
    if sets.ndim != 3 or sets.shape[-1] != 4 or not len(sets):
        raise ValueError(f"endpoint sets must have shape (S >= 1, X, 4), got {sets.shape}")
    rounded = np.round(sets, 6)  # cell centres; no float noise on the wire
    return Endpoints(sets=rounded.tolist(), report=_json_safe(report))


def endpoints_to_tensordict(msg: Endpoints, cell: float = 0.1) -> TensorDict:
    """Turn an ``Endpoints`` message into a TensorDict of batch size [S] (one row per candidate set).

    Keys: ``start`` and ``goal`` (S, X, 2) float32 metres; ``start_cell`` and ``goal_cell``
    (S, X, 2) int64 cell indices (ix, iy), the cell whose centre is nearest.

    Args:
        msg: a decoded message (``bus.wire.codec.decode(..., expected=Endpoints)``).
        cell: side of the room's cells, m (``RoomConfig.cell``).
    """
    from tensordict import TensorDict  # imported here: it costs seconds and the service does not need it

    sets = torch.as_tensor(msg.sets, dtype=torch.float64)
    if sets.ndim != 3 or sets.shape[-1] != 4:
        raise ValueError(f"Endpoints.sets must be S x X x 4, got shape {tuple(sets.shape)}")
    cells = torch.round(sets / cell - 0.5).to(torch.int64)
    return TensorDict(
        {
            "start": sets[..., 0:2].float(),
            "goal": sets[..., 2:4].float(),
            "start_cell": cells[..., 0:2],
            "goal_cell": cells[..., 2:4],
        },
        batch_size=[sets.shape[0]],
    )
