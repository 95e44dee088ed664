"""The replay's prioritized buffer: torchrl's `TensorDictPrioritizedReplayBuffer`, fed and read
in bus messages, with a pickle-free checkpoint.

Stored keys are a transition's, as `bus.wire.transition` declares them once (torchrl's names, which the
learner's loss reads): a `TransitionBatch`'s TensorDict goes into the storage as it arrived, and a
sample's TensorDict goes out with the same keys.

Priorities: `extend` reads the "priority" key of the added TensorDict and writes
(p + eps) ** alpha into the sampler's sum and min trees, so the actors' initial priorities are the
ones sampled with (checked in tests/test_replay_buffer.py). `sample` returns torchrl's "index" and
"priority_weight" = (p_i / p_min) ** -beta, whose maximum over the buffer is 1 (PER eq. (2),
normalised by max w).

Indices on the wire are item keys, as in Reverb: the insertion number of a transition (0, 1,
2, ... over the buffer's life), not its storage slot. Slot = key % capacity, and a
`PriorityUpdate` is applied only where that slot still holds that key, so an update that arrives
after its transition was overwritten (FIFO) is dropped and counted as stale instead of landing on
a newer transition.

Checkpoint (`save` / `load`): a folder with `transitions.safetensors` (the first `len` entries
under their wire names, checked on load by the bus's own validation, and the sum-tree values,
i.e. exact sampling priorities) and `state.json` (format, counters,
cursor, alpha, the data file's sha256). It is written to a temporary folder, fsynced and renamed
into place with its directory fsynced (`bus.role.files.swap_in`), so the log segments it replaces may
be deleted once `save` returns; torchrl's own `dumps` is not used because it writes the whole
capacity and a pickle.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import safetensors.torch
import torch
from safetensors.torch import load as load_safetensors  # bytes -> tensors; never a pickle
from torchrl.data import LazyTensorStorage, TensorDictPrioritizedReplayBuffer

from risnoma.bus.role.files import swap_in, write_durable
from risnoma.bus.wire.messages import PriorityUpdate, RunDims, SampleBatch, TransitionBatch
from risnoma.bus.wire.transition import FIELDS_BY_NAME, PRIORITY_KEY, as_transitions, from_flat, to_flat
from risnoma.bus.wire.validate import Invalid, check_transition_tensors
from risnoma.replay.config import ReplayConfig
from risnoma.replay.torchrl_state import priority_eps, set_tree_values, set_writer_cursor, tree_values, writer_cursor

log = logging.getLogger("risnoma.replay")

FORMAT = "risnoma.ReplayCheckpoint"
FORMAT_VERSION = 2  # 2: one-hot bool actions and the current action_mask (bus.wire.transition)
_DATA = "transitions.safetensors"
_STATE = "state.json"
_TREE = "_sum_tree"
_KEYS = "_item_key"


class CheckpointError(RuntimeError):
    """A replay checkpoint that cannot be read or does not fit this buffer; the text says why."""


def make_buffer(cfg: ReplayConfig, seed: int | None = None) -> TensorDictPrioritizedReplayBuffer:
    """torchrl's `TensorDictPrioritizedReplayBuffer` over a `LazyTensorStorage` of `cfg.capacity`,
    sampling `cfg.batch_size` by (p + eps) ** alpha with importance weights under "priority_weight"
    (the key `DQNLoss` reads); priorities come from the "priority" key. The one builder: the replay
    service and the single-process trainer both use it."""
    rb = TensorDictPrioritizedReplayBuffer(
        alpha=cfg.alpha,
        beta=cfg.beta_start,
        storage=LazyTensorStorage(cfg.capacity),
        batch_size=cfg.batch_size,
        priority_key=PRIORITY_KEY,
    )
    if seed is not None:
        rb.set_rng(torch.Generator().manual_seed(seed))
    return rb


class PrioritizedReplay:
    """Transitions in, `SampleBatch`es out, priorities updated by index.

    Args:
        cfg: capacity, alpha, beta schedule, seed.
        dims: the run's dimensions (checked again when a checkpoint is loaded).
    """

    def __init__(self, cfg: ReplayConfig, dims: RunDims) -> None:
        self.cfg, self.dims = cfg, dims
        self.rb = self._make()
        self.sampled_batches = 0
        self.ignored_indices = 0
        self.stale_updates = 0
        self.inserted = 0  # item keys handed out so far
        self._item_keys = torch.full((cfg.capacity,), -1, dtype=torch.int64)

    def _make(self) -> TensorDictPrioritizedReplayBuffer:
        return make_buffer(self.cfg, self.cfg.seed)

    def __len__(self) -> int:
        return len(self.rb)

    @property
    def beta(self) -> float:
        """The importance-sampling exponent for the next batch (linear in sampled batches)."""
        if self.cfg.beta_samples <= 0:
            return self.cfg.beta_end
        return self.cfg.beta_at(self.sampled_batches / self.cfg.beta_samples)

    # ---- in and out ------------------------------------------------------------------
    def add(self, tb: TransitionBatch) -> int:
        """Store a (validated) batch with its initial priorities; returns how many were stored."""
        n = len(tb)
        if n == 0:
            return 0
        slots = self.rb.extend(tb.data).reshape(-1)
        self._item_keys[slots] = torch.arange(self.inserted, self.inserted + n)
        self.inserted += n
        return n

    def sample(self, n: int, learner_id: str, seq: int) -> SampleBatch:
        """Sample `n` transitions by priority; the batch carries their current priorities."""
        self.rb.sampler.beta = self.beta
        td = self.rb.sample(batch_size=n)
        self.sampled_batches += 1
        slots = td["index"].to(torch.int64).reshape(n)
        weight = td["priority_weight"].to(torch.float32).reshape(n)
        data = as_transitions(td)
        data.set("priority", self.priorities(slots).clamp_min(torch.finfo(torch.float32).tiny))
        keys = self._item_keys[slots].clone()
        return SampleBatch(TransitionBatch(data, actor_id="replay", seq=seq), keys, weight, learner_id, seq)

    def slots_of(self, keys: torch.Tensor) -> torch.Tensor:
        """Storage slots of item keys, -1 where the key is not (or no longer) in the buffer."""
        keys = keys.to(torch.int64).reshape(-1)
        slots = torch.where(keys >= 0, keys % self.cfg.capacity, torch.zeros_like(keys))
        present = (keys >= 0) & (slots < len(self)) & (self._item_keys[slots] == keys)
        return torch.where(present, slots, torch.full_like(slots, -1))

    def priorities(self, index: torch.Tensor) -> torch.Tensor:
        """Current raw priorities p (not p ** alpha) of storage slots `index`, from the sum tree."""
        tree = tree_values(self.rb, index).to(torch.float64).reshape(index.shape)
        if self.cfg.alpha == 0:
            return torch.ones(index.shape, dtype=torch.float32)
        return (tree ** (1.0 / self.cfg.alpha) - priority_eps(self.rb)).clamp_min(0).to(torch.float32)

    def update(self, msg: PriorityUpdate) -> int:
        """Apply new priorities by item key; returns how many were applied.

        Keys never handed out, or with a bad priority, are dropped and counted in `ignored_indices`
        (with a warning); keys whose transition has been overwritten since are dropped and counted
        in `stale_updates` (normal under load, not logged).
        """
        keys, priority = msg.index.to(torch.int64).reshape(-1), msg.priority.to(torch.float32).reshape(-1)
        slots = self.slots_of(keys)
        good = torch.isfinite(priority) & (priority > 0)
        known = (keys >= 0) & (keys < self.inserted)
        ok = good & (slots >= 0)
        bad = int((~(good & known)).sum())
        self.stale_updates += int((good & known & (slots < 0)).sum())
        if bad:
            self.ignored_indices += bad
            log.warning(
                "ignored %d priority update(s) from %s naming an item key never handed out (< %d) or "
                "with a bad priority (%d so far)",
                bad,
                msg.learner_id,
                self.inserted,
                self.ignored_indices,
            )
        if ok.any():
            self.rb.update_priority(slots[ok], priority[ok])
        return int(ok.sum())

    # ---- checkpoint ------------------------------------------------------------------
    def save(self, path: Path, extra: dict[str, Any] | None = None) -> Path:
        """Write the buffer to folder `path` (atomically replaced); `extra` goes into state.json."""
        path = Path(path)
        n = len(self)
        tensors: dict[str, torch.Tensor] = {}
        if n:
            index = torch.arange(n)
            tensors = {name: t.contiguous() for name, t in to_flat(self.rb.storage[index]).items()}
            tensors[_TREE] = tree_values(self.rb, index).to(torch.float32).reshape(n)
            tensors[_KEYS] = self._item_keys[:n].clone()
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        try:
            self._write(tmp, path, tensors, n, extra)
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)  # a full disk: give back what the attempt took
            raise
        return path

    def _write(
        self, tmp: Path, path: Path, tensors: dict[str, torch.Tensor], n: int, extra: dict[str, Any] | None
    ) -> None:
        data = safetensors.torch.save(tensors, metadata={"format": FORMAT})
        write_durable(tmp / _DATA, data)
        state = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "size": n,
            "capacity": self.cfg.capacity,
            "cursor": writer_cursor(self.rb),
            "alpha": self.cfg.alpha,
            "obs_dim": self.dims.obs_dim,
            "nvec": list(self.dims.nvec),
            "sampled_batches": self.sampled_batches,
            "inserted": self.inserted,
            "sha256": hashlib.sha256(data).hexdigest(),
            "extra": extra or {},
        }
        write_durable(tmp / _STATE, json.dumps(state, indent=1))
        swap_in(tmp, path, path.with_name(f".{path.name}.old-{os.getpid()}"))  # fsynced: bus.role.files

    def load(self, path: Path) -> dict[str, Any]:
        """Replace the contents with checkpoint `path`; returns its state.json.

        Raises:
            CheckpointError: unreadable, corrupt or incompatible; the buffer is then left as it was.
        """
        path = Path(path)
        try:
            state = json.loads((path / _STATE).read_text())
            data = (path / _DATA).read_bytes()
        except (OSError, ValueError) as exc:
            raise CheckpointError(f"{path}: cannot read the checkpoint ({exc})") from None
        if not isinstance(state, dict) or state.get("format") != FORMAT or state.get("version") != FORMAT_VERSION:
            raise CheckpointError(f"{path}: not a {FORMAT} version {FORMAT_VERSION} checkpoint")
        if hashlib.sha256(data).hexdigest() != state.get("sha256"):
            raise CheckpointError(f"{path}: {_DATA} does not match its checksum (corrupt or truncated)")
        try:
            tensors = load_safetensors(data)
        except Exception as exc:  # safetensors raises its own error types on malformed data
            raise CheckpointError(f"{path}: {_DATA} is not valid safetensors ({exc})") from None
        n = int(state.get("size", -1))
        if [state.get("obs_dim"), state.get("nvec")] != [self.dims.obs_dim, list(self.dims.nvec)]:
            raise CheckpointError(
                f"{path}: written for obs_dim={state.get('obs_dim')} nvec={state.get('nvec')}, "
                f"this run has obs_dim={self.dims.obs_dim} nvec={list(self.dims.nvec)}"
            )
        if state.get("capacity") != self.cfg.capacity:
            raise CheckpointError(
                f"{path}: written with capacity {state.get('capacity')}, this replay has "
                f"{self.cfg.capacity} (item keys map to slots by capacity)"
            )
        if not 0 <= n <= self.cfg.capacity:
            raise CheckpointError(f"{path}: holds {n} transitions, capacity is {self.cfg.capacity}")
        self._check_tensors(path, tensors, n)
        rb = self._make()
        if n:
            rb.extend(from_flat({name: tensors[name] for name in FIELDS_BY_NAME}, n))
            tree = tensors[_TREE]
            if state.get("alpha") == self.cfg.alpha:  # exact: write the trees as they were
                set_tree_values(rb, torch.arange(n), tree)
            else:  # another alpha: recover p and let the sampler apply the new one
                old_alpha = float(state["alpha"])
                raw = tree.double() ** (1.0 / old_alpha) if old_alpha else torch.ones(n, dtype=torch.float64)
                rb.update_priority(torch.arange(n), raw.float().clamp_min(1e-8))
            cursor = int(state.get("cursor", n))
            if n == self.cfg.capacity and 0 <= cursor < n:
                set_writer_cursor(rb, cursor)  # keep the FIFO overwrite order of a full buffer
        item_keys = torch.full((self.cfg.capacity,), -1, dtype=torch.int64)
        if n:
            item_keys[:n] = tensors[_KEYS]
        self.rb, self._item_keys = rb, item_keys
        self.inserted = int(state.get("inserted", n))
        self.sampled_batches = int(state.get("sampled_batches", 0))
        return state

    def _check_tensors(self, path: Path, tensors: dict[str, torch.Tensor], n: int) -> None:
        """The stored transitions pass the bus's validation (one declaration); tree and keys fit."""
        if n == 0:
            return
        for key, dtype in ((_TREE, torch.float32), (_KEYS, torch.int64)):
            t = tensors.get(key)
            if t is None or t.dtype != dtype or tuple(t.shape) != (n,):
                raise CheckpointError(f"{path}: {key!r} is missing or not {dtype}[{n}]")
        missing = sorted(set(FIELDS_BY_NAME) - set(tensors))
        if missing:
            raise CheckpointError(f"{path}: {_DATA} lacks {missing}")
        stored = {name: tensors[name] for name in FIELDS_BY_NAME}
        try:
            held = check_transition_tensors(stored, self.dims)
            if held != n:
                raise Invalid(f"holds {held} transitions, state.json says {n}")
        except Invalid as exc:
            raise CheckpointError(f"{path}: {exc}") from None
        tree = tensors[_TREE]
        if not bool(torch.isfinite(tree).all() and (tree > 0).all()):
            raise CheckpointError(f"{path}: priorities must be finite and > 0")
        keys = tensors[_KEYS]
        if bool(((keys < 0) | (keys % self.cfg.capacity != torch.arange(n))).any()):
            raise CheckpointError(f"{path}: item keys do not match their slots (capacity {self.cfg.capacity})")


def find_checkpoint(path: Path) -> Path | None:
    """`path` if it holds a checkpoint, else a leftover of an interrupted swap (`.name.old-PID`), else None."""
    path = Path(path)
    if (path / _STATE).exists():
        return path
    olds = sorted(path.parent.glob(f".{path.name}.old-*"), key=lambda p: p.stat().st_mtime, reverse=True)
    return next((p for p in olds if (p / _STATE).exists()), None)
