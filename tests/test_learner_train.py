"""Single-process training on a small fixed instance: it learns, every algo runs, checkpoints
round-trip and resume continues the counters."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from risnoma.actors.room import RoomConfig, RoomEnv
from risnoma.learner.checkpoint import load_checkpoint, read_state
from risnoma.policy.config import LearnerConfig
from risnoma.replay.config import ReplayConfig
from risnoma.learner.evaluate import evaluate_policy
from risnoma.learner.synthetic import random_mask
from risnoma.learner.train import TrainConfig, TrainResult, train

# Three robots near the AP, K = 10 (M = 2), fixed endpoints, horizon 15: small and fast.
ENDPOINTS = ((1.25, 1.35, 1.45, 0.35), (2.25, 1.25, 2.05, 0.45), (3.05, 1.15, 3.45, 0.25))


@pytest.fixture(scope="module")
def room() -> RoomConfig:
    return RoomConfig(elements=10, start_band=((1.0, 3.5), (1.0, 1.4)), goal_band=((1.0, 3.5), (0.0, 0.5)),
                      endpoints=ENDPOINTS)


def _cfg(out: Path, frames: int, algo: str = "d3qn", seed: int = 0, **kw: object) -> TrainConfig:
    learner = LearnerConfig(algo=algo, hidden=(128, 128), lr=1e-3)
    return TrainConfig(single_process=True, learner=learner, replay=ReplayConfig(batch_size=64), frames=frames, envs=8, warmup_frames=500,
                       out=out, progress=False, seed=seed, **kw)


@pytest.fixture(scope="module")
def trained(room: RoomConfig, tmp_path_factory: pytest.TempPathFactory) -> TrainResult:
    torch.set_num_threads(1)
    return train(_cfg(tmp_path_factory.mktemp("run"), frames=4000), room)


def test_training_beats_random_on_the_same_endpoints(room: RoomConfig, trained: TrainResult) -> None:
    sets = np.array([ENDPOINTS] * 16)
    random_returns = [r.episode_return for r in evaluate_policy(room, "random", sets, seed=5,
                                                                env=RoomEnv(room, batch_size=[16]))]
    learned = evaluate_policy(room, "learned", sets[:1], trained.learner)[0]
    assert learned.arrived
    assert learned.episode_return > max(random_returns)
    assert learned.episode_return > np.mean(random_returns) + 4.0


def test_counters_and_files(trained: TrainResult) -> None:
    c = trained.counters
    assert c["frames"] >= 4000 and c["episodes"] > 100 and c["updates"] == trained.learner.updates > 500
    rows = list(csv.DictReader((trained.out / "metrics.csv").open()))
    assert rows and int(rows[-1]["frames"]) == c["frames"] and np.isfinite(float(rows[-1]["loss"]))
    episodes = list(csv.DictReader((trained.out / "episodes.csv").open()))
    assert len(episodes) == c["episodes"]
    assert read_state(trained.out / "checkpoint")["counters"] == c


@pytest.mark.parametrize("algo", ["d3qn", "double", "dueling", "dqn"])
def test_each_algo_trains(room: RoomConfig, tmp_path: Path, algo: str) -> None:
    result = train(_cfg(tmp_path, frames=800, algo=algo), room)
    assert result.learner.cfg.algo == algo
    assert result.learner.net.dueling == (algo in ("d3qn", "dueling"))
    assert result.learner.loss.double_dqn == (algo in ("d3qn", "double"))
    assert result.counters["updates"] > 0
    assert np.isfinite(float(list(csv.DictReader((tmp_path / "metrics.csv").open()))[-1]["loss"]))


def test_checkpoint_gives_identical_greedy_actions(room: RoomConfig, trained: TrainResult) -> None:
    loaded, state = load_checkpoint(trained.out / "checkpoint")
    assert state["counters"] == trained.counters and loaded.updates == trained.learner.updates
    gen = torch.Generator().manual_seed(0)
    from tensordict import TensorDict

    td = TensorDict(observation=torch.rand(500, room.obs_dim, generator=gen),
                    action_mask=random_mask(500, room.nvec, generator=gen), batch_size=[500])
    a = trained.learner.act(td.clone())
    b = loaded.act(td.clone())
    assert torch.equal(a["action"], b["action"])
    torch.testing.assert_close(a["action_value"], b["action_value"], rtol=0, atol=0)
    saved, restored = trained.learner.state_tensors(), loaded.state_tensors()
    assert saved.keys() == restored.keys()
    for key, value in saved.items():
        assert torch.equal(value, restored[key]), key


def test_resume_continues_counters(room: RoomConfig, trained: TrainResult, tmp_path: Path) -> None:
    before = trained.counters  # the buffer starts empty on resume: 500 warm-up frames, then updates
    cfg = _cfg(tmp_path, frames=before["frames"] + 800, resume=trained.out / "checkpoint")
    resumed = train(cfg, room)
    after = resumed.counters
    assert after["frames"] >= before["frames"] + 800
    assert after["updates"] > before["updates"] and after["episodes"] > before["episodes"]
    assert read_state(tmp_path / "checkpoint")["counters"]["updates"] == after["updates"]
