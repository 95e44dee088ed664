"""The network's cell embedding (`[learner] cell_embedding`): it looks up the cell each robot
stands in, exactly the env's own cell, learns only the rows of the cells a batch visits, and
travels through checkpoints and snapshots with the room's grid; a bad width or a missing grid is
refused by name."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from risnoma.actors.room import RoomEnv, random_policy
from risnoma.learner.checkpoint import (
    learner_from_snapshot,
    load_checkpoint,
    read_snapshots,
    save_checkpoint,
    write_snapshot,
)
from risnoma.learner.loss import Learner
from risnoma.learner.synthetic import random_batch
from risnoma.policy.config import LearnerConfig
from risnoma.policy.network import BranchingQNet, build_network
from risnoma.policy.room_config import RoomConfig

ROOM = RoomConfig()
CFG = LearnerConfig(hidden=(16,), cell_embedding=4)


def _cell_index(net: BranchingQNet, observation: torch.Tensor) -> torch.Tensor:
    """The flat cells the network looks up: which rows of its table the observation selects."""
    widened = net._with_cells(observation)
    vectors = widened[..., net.obs_dim :].unflatten(-1, (ROOM.robots, -1))  # [B, X, E]
    assert net.embed is not None
    # each vector is one row of the table: find it (rows are distinct random normals)
    return torch.cdist(vectors.reshape(-1, vectors.shape[-1]), net.embed.weight).argmin(-1).view(vectors.shape[:2])


def test_the_cell_looked_up_is_the_cell_the_robot_stands_in() -> None:
    torch.manual_seed(0)
    net = build_network(CFG, ROOM.obs_dim, ROOM.nvec, ROOM.cells)
    env = RoomEnv(ROOM, batch_size=[16], seed=3)
    policy = random_policy(ROOM, seed=3)
    td = env.reset()
    seen = 0
    for _ in range(12):  # starts, goals' corners of the room, every row of the batch
        assert torch.equal(_cell_index(net, td["observation"]), env.pos)
        seen += int(env.pos.numel())
        td = env.step(policy(td))["next"]
    assert seen == 12 * 16 * ROOM.robots


def test_a_first_update_learns_only_the_rows_of_the_cells_in_the_batch() -> None:
    learner = Learner(CFG, ROOM.obs_dim, ROOM.nvec, seed=1, cells=ROOM.cells)
    batch = random_batch(8, ROOM.nvec, ROOM.obs_dim, generator=torch.Generator().manual_seed(2))
    batch["observation"] = batch["observation"].abs().clamp(max=0.999)  # positions in [0, 1)
    batch["next", "observation"] = batch["observation"].clone()
    before = learner.net.embed.weight.detach().clone()  # type: ignore[union-attr]
    learner.update(batch)
    changed = (learner.net.embed.weight.detach() != before).any(-1)  # type: ignore[union-attr]
    nx, ny = ROOM.grid
    pos = batch["observation"][:, : 2 * ROOM.robots]
    cells = ((pos[:, 0::2] * nx).floor() * ny + (pos[:, 1::2] * ny).floor()).long()
    assert set(torch.nonzero(changed).flatten().tolist()) == set(cells.flatten().tolist())


def test_checkpoints_and_snapshots_keep_the_embedding(tmp_path: Path) -> None:
    learner = Learner(CFG, ROOM.obs_dim, ROOM.nvec, seed=4, cells=ROOM.cells)
    batch = random_batch(16, ROOM.nvec, ROOM.obs_dim, generator=torch.Generator().manual_seed(5))
    batch["observation"] = batch["observation"].abs().clamp(max=0.999)
    learner.update(batch)
    obs = batch["observation"]
    want = learner.net.q_values(obs).detach()
    back, _ = load_checkpoint(save_checkpoint(tmp_path / "ckpt", learner, room=ROOM))
    assert back.cells == ROOM.cells
    assert torch.equal(back.net.q_values(obs).detach(), want)
    write_snapshot(tmp_path, learner, {"time_s": 1.0})
    ((meta, tensors),) = read_snapshots(tmp_path)
    snap = learner_from_snapshot(meta, tensors, greedy_net="online")
    assert torch.equal(snap.net.q_values(obs).detach(), want)


def test_the_actor_and_the_learner_build_the_same_parameters() -> None:
    learner = Learner(CFG, ROOM.obs_dim, ROOM.nvec, seed=0, cells=ROOM.cells)
    actor = build_network(CFG, ROOM.obs_dim, ROOM.nvec, ROOM.cells)
    shapes = {k: v.shape for k, v in actor.state_dict().items()}
    assert shapes == {k: v.shape for k, v in learner.net.state_dict().items()}
    assert shapes["embed.weight"] == (80 * 60, 4)


def test_bad_widths_and_a_missing_grid_are_refused_by_name() -> None:
    with pytest.raises(ValueError, match="cell_embedding must be >= 0"):
        LearnerConfig(cell_embedding=-1)
    with pytest.raises(ValueError, match="cell embedding needs the room's"):
        build_network(CFG, ROOM.obs_dim, ROOM.nvec, None)
    with pytest.raises(ValueError, match="cell embedding needs the room's"):
        BranchingQNet(4, ROOM.nvec, (8,), cells=(3, 80, 60), embed=4)  # 2X positions do not fit in 4
    plain = build_network(LearnerConfig(hidden=(8,)), ROOM.obs_dim, ROOM.nvec, ROOM.cells)
    assert plain.embed is None and "embed.weight" not in plain.state_dict()
