"""The paper's network as an option (`[learner] conv_channels`): convolutional layers before the
dense trunk, for any batch shape; it learns, travels through checkpoints, is what actor and learner
both build, and a bad width is refused by name."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from risnoma.learner.checkpoint import load_checkpoint, save_checkpoint
from risnoma.learner.loss import Learner
from risnoma.learner.synthetic import random_batch
from risnoma.policy.config import LearnerConfig
from risnoma.policy.network import ConvStack, build_network
from risnoma.policy.room_config import RoomConfig

ROOM = RoomConfig()
CFG = LearnerConfig(hidden=(16, 16), conv_channels=(4, 4, 4))


def test_each_layer_halves_the_length_for_any_batch_shape() -> None:
    stack = ConvStack(23, (4, 4, 4))  # 23 -> 12 -> 6 -> 3
    assert stack.out_width == 3 * 4
    for lead in ((), (5,), (2, 3), (0,)):
        assert stack(torch.randn(*lead, 23)).shape == (*lead, 12)
    x = torch.randn(6, 23)
    assert torch.allclose(stack(x)[2], stack(x[2]))  # a row's features are its own


def test_the_convolutional_network_learns_a_batch() -> None:
    learner = Learner(CFG, ROOM.obs_dim, ROOM.nvec, seed=1, cells=ROOM.cells)
    assert any(isinstance(m, torch.nn.Conv1d) for m in learner.net.trunk.modules())
    batch = random_batch(32, ROOM.nvec, ROOM.obs_dim, generator=torch.Generator().manual_seed(2))
    first = float(learner.update(batch)["loss"])
    for _ in range(200):
        last = float(learner.update(batch)["loss"])
    assert last < 0.5 * first  # one fixed batch: its TD loss falls


def test_checkpoints_keep_it_and_actor_and_learner_build_the_same(tmp_path: Path) -> None:
    learner = Learner(CFG, ROOM.obs_dim, ROOM.nvec, seed=4, cells=ROOM.cells)
    obs = random_batch(8, ROOM.nvec, ROOM.obs_dim, generator=torch.Generator().manual_seed(5))["observation"]
    want = learner.net.q_values(obs).detach()
    back, _ = load_checkpoint(save_checkpoint(tmp_path / "ckpt", learner, room=ROOM))
    assert back.cfg.conv_channels == (4, 4, 4)
    assert torch.equal(back.net.q_values(obs).detach(), want)
    actor = build_network(CFG, ROOM.obs_dim, ROOM.nvec, ROOM.cells)
    assert {k: v.shape for k, v in actor.state_dict().items()} == {
        k: v.shape for k, v in learner.net.state_dict().items()
    }


def test_a_bad_width_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match="conv_channels must be positive"):
        LearnerConfig(conv_channels=(8, 0))
