"""The replay's prioritized buffer: initial priorities, updates, importance weights, checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from risnoma.bus.testing import transition_batch
from risnoma.bus.wire.messages import PriorityUpdate, RunDims
from risnoma.bus.wire.transition import TRANSITION_KEYS
from risnoma.replay.buffer import CheckpointError, PrioritizedReplay, find_checkpoint
from risnoma.replay.config import ReplayConfig

DIMS = RunDims()


def _filled(n_batches: int = 4, batch: int = 16, capacity: int = 1000, **kw: object) -> PrioritizedReplay:
    buf = PrioritizedReplay(ReplayConfig(capacity=capacity, seed=0, **kw), DIMS)  # type: ignore[arg-type]
    for i in range(n_batches):
        tb = transition_batch(batch, DIMS, seed=i)
        tb.data.set("priority", torch.ones(batch))
        buf.add(tb)
    return buf


def test_initial_priorities_are_honoured() -> None:
    buf = PrioritizedReplay(ReplayConfig(capacity=100, seed=0), DIMS)
    tb = transition_batch(64, DIMS)
    tb.data.set("priority", torch.ones(64))
    tb.data["priority"][5] = 1e4  # (1e4)^0.6 = 251 against 63 others of 1: about 80% of the mass
    buf.add(tb)
    counts = torch.bincount(torch.cat([buf.sample(64, "l0", i).index for i in range(20)]), minlength=64)
    assert counts[5] > 0.6 * counts.sum()
    assert counts[5] > 20 * counts[torch.arange(64) != 5].max()
    assert buf.priorities(torch.tensor([5, 6])).tolist() == pytest.approx([1e4, 1.0], rel=1e-4)


def test_sample_batch_fields() -> None:
    buf = _filled()
    sb = buf.sample(32, "l7", 3)
    assert sb.learner_id == "l7" and sb.seq == 3 and len(sb) == 32
    tb = sb.batch
    td = tb.data  # the transition's keys as declared once (bus.wire.transition), no renaming
    assert set(td.keys(include_nested=True, leaves_only=True)) == set(TRANSITION_KEYS)
    assert td["observation"].shape == (32, DIMS.obs_dim) and td["action"].shape == (32, DIMS.mask_dim)
    assert td["action"].dtype == torch.bool and td["next", "action_mask"].dtype == torch.bool
    assert td["next", "done"].shape == (32, 1) and td["next", "done"].dtype == torch.bool
    assert (sb.index >= 0).all() and (sb.index < len(buf)).all()
    # the stored rows are the ones the index names
    row = int(sb.index[0])
    source = transition_batch(16, DIMS, seed=row // 16)
    assert torch.equal(td["observation"][0], source.data["observation"][row % 16])
    assert torch.equal(td["action"][0], source.data["action"][row % 16])


def test_priority_updates_apply_and_bad_indices_are_counted() -> None:
    buf = _filled()
    applied = buf.update(PriorityUpdate(torch.tensor([3, 9, 64, 5000]), torch.tensor([50.0, 2.0, 7.0, 7.0]), "l0"))
    assert applied == 2 and buf.ignored_indices == 2
    assert buf.priorities(torch.tensor([3, 9, 10])).tolist() == pytest.approx([50.0, 2.0, 1.0], rel=1e-4)
    counts = torch.bincount(torch.cat([buf.sample(64, "l0", i).index for i in range(20)]), minlength=64)
    assert counts[3] == counts.max()


def test_updates_for_overwritten_transitions_are_stale() -> None:
    buf = _filled(n_batches=1, batch=16, capacity=40)
    keys = buf.sample(8, "l0", 0).index
    for i in range(3):  # 48 more: slots 0..23 now hold keys 40..63
        buf.add(transition_batch(16, DIMS, seed=10 + i))
    assert buf.inserted == 64 and len(buf) == 40
    applied = buf.update(PriorityUpdate(torch.cat([keys, torch.tensor([63])]), torch.full((9,), 9.0), "l0"))
    assert applied == 1 and buf.stale_updates == 8 and buf.ignored_indices == 0
    assert buf.priorities(torch.tensor([63 % 40])).tolist() == pytest.approx([9.0], rel=1e-4)
    assert set(buf.sample(64, "l0", 1).index.tolist()) <= set(range(24, 64))


def test_importance_weights_in_unit_interval_with_max_one() -> None:
    buf = _filled(beta_start=0.5)
    buf.update(
        PriorityUpdate(torch.arange(64), torch.rand(64, generator=torch.Generator().manual_seed(1)) * 10 + 0.01, "l0")
    )
    weights = torch.cat([buf.sample(64, "l0", i).priority_weight for i in range(30)])
    assert (weights > 0).all() and (weights <= 1.0 + 1e-6).all()
    # (p_i / p_min) ** -beta: the lowest-priority entry has weight exactly 1
    only = PrioritizedReplay(ReplayConfig(capacity=10, seed=0), DIMS)
    tb = transition_batch(2, DIMS)
    tb.data.set("priority", torch.tensor([1.0, 4.0]))
    only.add(tb)
    sb = only.sample(256, "l0", 0)
    assert sb.priority_weight[sb.index == 0].allclose(torch.tensor(1.0))
    assert sb.priority_weight[sb.index == 1].allclose(torch.tensor(4.0**0.6) ** -0.4)


def test_beta_anneals_linearly() -> None:
    buf = _filled(beta_start=0.4, beta_end=1.0, beta_samples=10)
    assert buf.beta == pytest.approx(0.4)
    for i in range(5):
        buf.sample(8, "l0", i)
    assert buf.beta == pytest.approx(0.7)
    for i in range(10):
        buf.sample(8, "l0", i)
    assert buf.beta == pytest.approx(1.0)


def test_capacity_bounds_size() -> None:
    buf = _filled(n_batches=5, batch=16, capacity=50)
    assert len(buf) == 50


@pytest.mark.parametrize("capacity", [1000, 40])  # partly filled, and full with the cursor mid-way
def test_checkpoint_round_trip(tmp_path: Path, capacity: int) -> None:
    buf = _filled(n_batches=3, batch=16, capacity=capacity)
    buf.update(PriorityUpdate(torch.tensor([1, 2, 30]), torch.tensor([9.0, 0.05, 3.0]), "l0"))
    for i in range(3):
        buf.sample(8, "l0", i)
    buf.save(tmp_path / "ckpt", extra={"limiter": {"inserts": 48, "samples": 24}})
    back = PrioritizedReplay(ReplayConfig(capacity=capacity, seed=0), DIMS)
    state = back.load(tmp_path / "ckpt")
    assert state["extra"]["limiter"] == {"inserts": 48, "samples": 24}
    assert len(back) == len(buf) and back.sampled_batches == 3
    n = len(buf)
    index = torch.arange(n)
    assert torch.equal(back.rb.sampler._sum_tree[index], buf.rb.sampler._sum_tree[index])
    assert back.rb.sampler._min_tree.query(0, n) == buf.rb.sampler._min_tree.query(0, n)
    a, b = buf.rb.storage[index], back.rb.storage[index]
    for key in TRANSITION_KEYS:
        if key == "priority":
            continue  # the sampling priority lives in the trees (compared above)
        assert torch.equal(a[key], b[key]), key
    assert back.rb._writer._cursor == buf.rb._writer._cursor and back.inserted == buf.inserted == 48
    assert torch.equal(back._item_keys, buf._item_keys)
    # the next insert overwrites the same slot in both
    tb = transition_batch(4, DIMS, seed=99)
    buf.add(tb)
    back.add(tb)
    assert torch.equal(buf.rb.storage[index]["observation"], back.rb.storage[index]["observation"])
    assert not list(tmp_path.glob(".ckpt.*"))  # no temporary folders left behind


def test_checkpoint_replaces_previous(tmp_path: Path) -> None:
    buf = _filled(n_batches=1)
    buf.save(tmp_path / "ckpt")
    buf.add(transition_batch(16, DIMS, seed=5))
    buf.save(tmp_path / "ckpt")
    back = PrioritizedReplay(ReplayConfig(capacity=1000), DIMS)
    back.load(find_checkpoint(tmp_path / "ckpt"))  # type: ignore[arg-type]
    assert len(back) == 32
    assert find_checkpoint(tmp_path / "nothing") is None


def _corrupt_data(path: Path) -> None:
    data = bytearray((path / "transitions.safetensors").read_bytes())
    data[-10] ^= 0xFF
    (path / "transitions.safetensors").write_bytes(bytes(data))


def _corrupt_state(path: Path) -> None:
    (path / "state.json").write_text("{not json")


def _wrong_dims(path: Path) -> None:
    state = json.loads((path / "state.json").read_text())
    state["obs_dim"] = 5
    (path / "state.json").write_text(json.dumps(state))


@pytest.mark.parametrize(
    "damage,message",
    [
        (_corrupt_data, "does not match its checksum"),
        (_corrupt_state, "cannot read the checkpoint"),
        (_wrong_dims, "written for obs_dim=5"),
    ],
)
def test_corrupt_checkpoint_is_refused_and_buffer_stays_usable(tmp_path: Path, damage: object, message: str) -> None:
    _filled(n_batches=2).save(tmp_path / "ckpt")
    damage(tmp_path / "ckpt")  # type: ignore[operator]
    buf = _filled(n_batches=1)
    with pytest.raises(CheckpointError, match=message):
        buf.load(tmp_path / "ckpt")
    assert len(buf) == 16
    buf.add(transition_batch(8, DIMS, seed=3))
    assert len(buf.sample(8, "l0", 0)) == 8 and len(buf) == 24
