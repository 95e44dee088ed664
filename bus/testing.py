"""Helpers for tests and benchmarks: one valid message of every type, free ports, equality."""

from __future__ import annotations

import dataclasses
import json
import socket
import subprocess

import torch
import zenoh
from tensordict import TensorDict, TensorDictBase

from risnoma.bus.wire.messages import (
    Ack,
    Demand,
    Endpoints,
    Message,
    Metrics,
    PriorityUpdate,
    RunDims,
    SampleBatch,
    TransitionBatch,
    Weights,
)


def stop_process(proc: subprocess.Popen, timeout: float = 15.0) -> None:
    """SIGTERM a child process (if it still runs), wait up to `timeout` s, then SIGKILL it."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def plain_zenoh_config(endpoint: str | None = None) -> zenoh.Config:
    """A Zenoh configuration with none of risnoma's settings: a client of `endpoint` (an outsider
    attacking the bus, as the fuzz and chaos benches and the stranger tests do), or with no endpoint
    a peer that scouts and listens nowhere (a session of its own, for in-process tests)."""
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    if endpoint is None:
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", "[]")
    else:
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return conf


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def transition_batch(
    batch: int = 8, dims: RunDims | None = None, seed: int = 0, actor_id: str = "a0", seq: int = 0
) -> TransitionBatch:
    """A valid random TransitionBatch (actions allowed by their masks, one choice per branch)."""
    dims = dims or RunDims()
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(batch, dims.mask_dim, generator=g) < 0.7
    choice, parts = [], []
    for part in mask.split(list(dims.nvec), -1):
        part |= ~part.any(-1, keepdim=True)  # at least one allowed choice per branch
        parts.append(part)
        choice.append(torch.multinomial(part.float(), 1, generator=g).squeeze(-1))
    mask = torch.cat(parts, -1)
    action = torch.cat([torch.nn.functional.one_hot(c, n) for c, n in zip(choice, dims.nvec, strict=True)], -1).bool()
    done = torch.rand(batch, 1, generator=g) < 0.2
    data = TensorDict(
        {
            "observation": torch.randn(batch, dims.obs_dim, generator=g),
            "action_mask": mask,
            "action": action,
            "next": {
                "observation": torch.randn(batch, dims.obs_dim, generator=g),
                "action_mask": torch.rand(batch, dims.mask_dim, generator=g) < 0.9,
                "reward": torch.randn(batch, 1, generator=g),
                "done": done,
                "terminated": done & (torch.rand(batch, 1, generator=g) < 0.5),
            },
            "priority": torch.rand(batch, generator=g) + 0.1,
            "weights_version": torch.full((batch,), 3, dtype=torch.int64),
            "demo": torch.zeros(batch, dtype=torch.bool),
            "steps_to_next_obs": torch.ones(batch, dtype=torch.int64),
        },
        batch_size=[batch],
    )
    data["next", "original_reward"] = data["next", "reward"].clone()  # a one-step transition's r_t
    return TransitionBatch(data, actor_id=actor_id, seq=seq)


def sample_messages(dims: RunDims | None = None, batch: int = 8) -> list[Message]:
    """One valid message of every type."""
    tb = transition_batch(batch, dims)
    net = torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.BatchNorm1d(3))
    return [
        tb,
        SampleBatch(
            transition_batch(batch, dims, seed=1, actor_id="replay"),
            torch.arange(batch) * 7,
            torch.rand(batch) + 0.01,
            "l0",
            5,
        ),
        PriorityUpdate(torch.arange(batch), torch.rand(batch) + 0.5, "l0"),
        Weights(12, {k: v.clone() for k, v in net.state_dict().items()}, "l0"),
        Demand("l0", 4),
        Ack("replay0", {"0": [[0, 12]], "1": [[3, 3], [7, 9]]}, {"1": [[4, 6]]}),
        Endpoints(
            [[[0.5, 1.0, 4.5, 3.0], [1.0, 1.0, 2.0, 2.0]], [[0.1, 0.2, 0.3, 0.4], [1.5, 2.5, 3.5, 4.5]]],
            {"model": "lstm-arima", "rmse": 0.12},
        ),
        Metrics("actor", "0", 1797070191.25, {"steps": 1000, "rate": 512.5, "phase": "explore", "ok": True}),
    ]


def messages_equal(a: object, b: object) -> bool:
    """Deep equality of messages, comparing tensors exactly (dtype, shape and values)."""
    if type(a) is not type(b):
        return False
    # b is of a's type; each branch says so for the type checker
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        return a.dtype == b.dtype and a.shape == b.shape and bool(torch.equal(a, b))
    if isinstance(a, TensorDictBase) and isinstance(b, TensorDictBase):
        fa, fb = a.flatten_keys("."), b.flatten_keys(".")
        return a.batch_size == b.batch_size and messages_equal(dict(fa.items()), dict(fb.items()))
    if dataclasses.is_dataclass(a):
        return all(messages_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(messages_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(messages_equal(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def small_system_config(connect_timeout_s: float = 90.0, shared_memory: bool = True) -> str:
    """The system configuration TOML of the process-level tests and benches: a small network,
    buffer and batches, so that `risnoma up` trains within a minute on two shared cores."""
    return f"""
[bus]
connect_timeout_s = {connect_timeout_s}
shared_memory = {"true" if shared_memory else "false"}
[room]
elements = 20
[actor]
envs = 8
batch = 64
[replay]
capacity = 20000
batch_size = 64
min_size = 256
samples_per_insert = 16.0
error_buffer = 4000.0
[learner]
hidden = [64, 64]
cell_embedding = 4
moves_first = true
[learner_service]
inflight = 2
weights_every = 10
eval_every_s = 0.0
eval_episodes = 2
"""
