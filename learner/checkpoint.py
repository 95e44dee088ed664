"""Checkpoints: safetensors for every tensor, JSON for counters and configuration. No pickle.

A checkpoint is a folder holding
- `tensors.safetensors`: online and target network parameters and the flattened Adam state
  (`online.*`, `target.*`, `optim.<param index>.<field>`), see `Learner.state_tensors`;
- `state.json`: format version, network shape (obs_dim, nvec), the learner config, the room
  config, run counters (frames, episodes, updates, ...) and the optimiser's param groups.
It is written to a temporary sibling folder first and renamed, so a crash never leaves half a
checkpoint behind.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import torch
from safetensors.torch import load_file, save, save_file

from risnoma.bus.role.files import swap_in, write_durable
from risnoma.learner.loss import Learner
from risnoma.policy.config import LearnerConfig

log = logging.getLogger("risnoma.learner")

FORMAT = "risnoma.learner.checkpoint"
VERSION = 1
TENSORS = "tensors.safetensors"
STATE = "state.json"


def _jsonable(value: Any) -> Any:
    """Dataclasses, tuples and paths to plain JSON values."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (torch.Tensor,)):
        return value.tolist()
    return value


def _on_host(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Detached, contiguous CPU tensors: what safetensors writes."""
    return {k: v.detach().contiguous().cpu() for k, v in tensors.items()}


def save_checkpoint(
    path: str | Path,
    learner: Learner,
    counters: Mapping[str, float] | None = None,
    room: Any = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write `learner` (and `counters`, the room config) to the folder `path`; returns it."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        _write(tmp, path, learner, counters, room, extra)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)  # a full disk: give back what the attempt took
        raise
    log.info("checkpoint written to %s (%d updates)", path, learner.updates)
    return path


def _write(
    tmp: Path,
    path: Path,
    learner: Learner,
    counters: Mapping[str, float] | None,
    room: Any,
    extra: dict[str, Any] | None,
) -> None:
    write_durable(tmp / TENSORS, save(_on_host(learner.state_tensors())))
    state = {
        "format": FORMAT,
        "version": VERSION,
        **_shape(learner),
        "learner": _jsonable(learner.cfg),
        "room": _jsonable(room),
        "counters": dict(counters or {}),
        "learner_state": _jsonable(learner.state_meta()),
        "extra": _jsonable(extra or {}),
    }
    write_durable(tmp / STATE, json.dumps(state, indent=2))
    swap_in(tmp, path, path.with_name(path.name + ".old"))  # fsynced (bus.role.files): a power cut keeps one of the two


def find_checkpoint(path: str | Path) -> Path | None:
    """The checkpoint folder `path` when it holds one, else the previous one that `save_checkpoint`
    set aside as `<path>.old` (a crash between its two renames), else None."""
    path = Path(path)
    for candidate in (path, path.with_name(path.name + ".old")):
        if (candidate / STATE).is_file():
            return candidate
    return None


def read_state(path: str | Path) -> dict[str, Any]:
    """The JSON half of a checkpoint, checked for format and version."""
    path = Path(path)
    file = path / STATE
    if not file.is_file():
        raise FileNotFoundError(f"{path} is not a checkpoint folder (no {STATE})")
    state = json.loads(file.read_text())
    if state.get("format") != FORMAT or state.get("version") != VERSION:
        raise ValueError(
            f"{file}: expected format {FORMAT!r} version {VERSION}, got "
            f"{state.get('format')!r} version {state.get('version')!r}"
        )
    return state


def learner_config_from_state(state: dict[str, Any]) -> LearnerConfig:
    """Rebuild the `LearnerConfig` stored in a checkpoint's state."""
    fields = {f.name for f in dataclasses.fields(LearnerConfig)}
    values = {k: v for k, v in state["learner"].items() if k in fields}
    for name in ("hidden", "conv_channels"):  # JSON lists, tuples in the config
        if name in values:
            values[name] = tuple(values[name])
    return LearnerConfig(**values)


def _shape(learner: Learner) -> dict[str, Any]:
    """The network's shape, as checkpoints and snapshots store it (JSON)."""
    cells = learner.cells
    return {"obs_dim": learner.obs_dim, "nvec": list(learner.nvec), "cells": list(cells) if cells else None}


def _cells(state: dict[str, Any]) -> tuple[int, int, int] | None:
    """The room's (robots, nx, ny) a checkpoint or snapshot stored (None: before cell embeddings)."""
    cells = state.get("cells")
    return (int(cells[0]), int(cells[1]), int(cells[2])) if cells else None


def load_checkpoint(
    path: str | Path, cfg: LearnerConfig | None = None, device: Any = "cpu"
) -> tuple[Learner, dict[str, Any]]:
    """Rebuild the `Learner` saved in `path` on `device` (tensors are stored from the CPU, so a
    checkpoint loads on either device); returns it and the checkpoint's JSON state.

    Args:
        path: the checkpoint folder.
        cfg: use this learner config instead of the stored one (it must give the same network).
        device: where the rebuilt learner runs.
    """
    path = Path(path)
    state = read_state(path)
    cfg = cfg if cfg is not None else learner_config_from_state(state)
    learner = Learner(cfg, state["obs_dim"], tuple(state["nvec"]), device=device, cells=_cells(state))
    tensors = load_file(str(path / TENSORS))
    learner.load_state(tensors, state["learner_state"])
    return learner, state


# ---- snapshots: the networks now and then, for measuring learning over wall time ----------------
SNAPSHOTS = "snapshots"


def write_snapshot(out: str | Path, learner: Learner, meta: dict[str, Any]) -> Path:
    """The online and target networks' parameters (safetensors, `Learner.network_tensors`) and
    `meta` (JSON: time, updates, frames...) as `<out>/snapshots/<updates>.safetensors` + `.json`;
    under a MB, about a millisecond. `bench/time_to_target.py` evaluates them after a run, so
    the run itself pays no evaluation."""
    folder = Path(out) / SNAPSHOTS
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"{learner.updates:09d}"
    save_file(_on_host(learner.network_tensors()), str(stem.with_suffix(".safetensors")))
    doc = {
        "updates": learner.updates,
        **_shape(learner),
        "learner": _jsonable(learner.cfg),
        **meta,
    }
    stem.with_suffix(".json").write_text(json.dumps(doc))
    return stem


def read_snapshots(out: str | Path) -> list[tuple[dict[str, Any], Path]]:
    """Every snapshot of a run folder, oldest first: (its JSON, its tensors file)."""
    folder = Path(out) / SNAPSHOTS
    found = []
    for meta in sorted(folder.glob("*.json")):
        tensors = meta.with_suffix(".safetensors")
        if tensors.is_file():
            found.append((json.loads(meta.read_text()), tensors))
    return found


def learner_from_snapshot(
    meta: dict[str, Any], tensors: Path, greedy_net: Literal["target", "online"] | None = None
) -> Learner:
    """A `Learner` holding a snapshot's networks, to act greedily with: by the snapshot's
    `greedy_net`, or `greedy_net` ("target", "online") when given."""
    cfg = learner_config_from_state({"learner": meta["learner"]})
    if greedy_net is not None:
        cfg = dataclasses.replace(cfg, greedy_net=greedy_net)
    learner = Learner(cfg, meta["obs_dim"], tuple(meta["nvec"]), cells=_cells(meta))
    learner.load_networks(load_file(str(tensors)))
    return learner
