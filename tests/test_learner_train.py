"""Single-process training on a small fixed instance: it learns, every algo runs, checkpoints
round-trip and resume continues the counters."""

from __future__ import annotations

import csv
import json
import signal
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from risnoma.actors.room import RoomEnv
from risnoma.learner.checkpoint import load_checkpoint, read_state
from risnoma.learner.evaluate import evaluate_policy
from risnoma.learner.synthetic import random_mask
from risnoma.learner.train import TrainConfig, TrainResult, train
from risnoma.learner.train import main as tr_main
from risnoma.policy.config import LearnerConfig
from risnoma.policy.room_config import RoomConfig
from risnoma.replay.config import ReplayConfig

pytestmark = pytest.mark.xdist_group("learner_train")  # the module's fixtures run once: its tests stay on one worker

# Three robots near the AP, K = 10 (M = 2), fixed endpoints, horizon 15: small and fast.
ENDPOINTS = ((1.25, 1.35, 1.45, 0.35), (2.25, 1.25, 2.05, 0.45), (3.05, 1.15, 3.45, 0.25))
ROOM_TOML = """
[room]
elements = 10
start_band = [[1.0, 3.5], [1.0, 1.4]]
goal_band = [[1.0, 3.5], [0.0, 0.5]]

[learner]
hidden = [32]
"""


@pytest.fixture(scope="module")
def room() -> RoomConfig:
    return RoomConfig(
        elements=10, start_band=((1.0, 3.5), (1.0, 1.4)), goal_band=((1.0, 3.5), (0.0, 0.5)), endpoints=ENDPOINTS
    )


def _cfg(out: Path, frames: int, algo: str = "d3qn", seed: int = 0, **kw: object) -> TrainConfig:
    """A small run; without demonstration rooms unless `demo_envs` is given (the plain learner)."""
    kw.setdefault("demo_envs", 0)
    learner = LearnerConfig(algo=algo, hidden=(128, 128), lr=1e-3)
    return TrainConfig(
        single_process=True,
        learner=learner,
        replay=ReplayConfig(batch_size=64),
        frames=frames,
        envs=8,
        warmup_frames=500,
        out=out,
        progress=False,
        seed=seed,
        **kw,
    )


@pytest.fixture(scope="module")
def trained(room: RoomConfig, tmp_path_factory: pytest.TempPathFactory) -> TrainResult:
    torch.set_num_threads(1)
    return train(_cfg(tmp_path_factory.mktemp("run"), frames=4000), room)


def test_training_beats_random_on_the_same_endpoints(room: RoomConfig, trained: TrainResult) -> None:
    sets = np.array([ENDPOINTS] * 16)
    random_returns = [
        r.episode_return for r in evaluate_policy(room, "random", sets, seed=5, env=RoomEnv(room, batch_size=[16]))
    ]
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

    td = TensorDict(
        observation=torch.rand(500, room.obs_dim, generator=gen),
        action_mask=random_mask(500, room.nvec, generator=gen),
        batch_size=[500],
    )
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


# Two candidate sets unlike the room's fixed ENDPOINTS (its robots permuted): the file must win.
CANDIDATES = [[ENDPOINTS[1], ENDPOINTS[2], ENDPOINTS[0]], [ENDPOINTS[2], ENDPOINTS[0], ENDPOINTS[1]]]


@pytest.fixture
def restore_signals() -> Iterator[None]:
    """`main` installs SIGINT/SIGTERM handlers (bus.role.process); give pytest its own back."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    for sig, handler in saved.items():
        signal.signal(sig, handler)


@pytest.mark.parametrize("explore", ["joint", "branch"])
def test_episodes_start_at_the_endpoint_file_sets(
    room: RoomConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, explore: str
) -> None:
    drawn: list[tuple[RoomEnv, torch.Tensor, torch.Tensor]] = []
    draw = RoomEnv._draw_endpoints

    def spy(self: RoomEnv, which: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        starts, goals = draw(self, which)
        drawn.append((self, starts, goals))
        return starts, goals

    monkeypatch.setattr(RoomEnv, "_draw_endpoints", spy)
    (tmp_path / "sets.json").write_text(json.dumps({"sets": CANDIDATES}))
    result = train(_cfg(tmp_path / "run", frames=400, endpoints=tmp_path / "sets.json", explore=explore), room)
    assert result.counters["episodes"] > 10
    geo = drawn[0][0].geometry
    cells = [tuple((geo.cell_of(*r[:2]), geo.cell_of(*r[2:])) for r in s) for s in CANDIDATES]
    seen = [
        tuple(zip(s.tolist(), g.tolist(), strict=True))
        for _, starts, goals in drawn
        for s, g in zip(starts, goals, strict=True)
    ]
    assert len(seen) > result.counters["episodes"] and set(seen) == set(cells)  # every episode, both sets


def test_demonstration_rooms_train_the_margin_loss_on_the_same_sets(
    room: RoomConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """--demo-envs 2 --demo-weight 1: two planner rooms beside the 8, on the same candidate sets;
    the margin loss is trained and logged; frames count the learner's rooms only."""
    drawn: list[tuple[int, torch.Tensor, torch.Tensor]] = []
    draw = RoomEnv._draw_endpoints

    def spy(self: RoomEnv, which: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        starts, goals = draw(self, which)
        drawn.append((int(self.batch_size[0]), starts, goals))
        return starts, goals

    monkeypatch.setattr(RoomEnv, "_draw_endpoints", spy)
    (tmp_path / "sets.json").write_text(json.dumps({"sets": CANDIDATES}))
    cfg = _cfg(tmp_path / "run", frames=800, endpoints=tmp_path / "sets.json", demo_envs=2)
    assert cfg.learner.demo_weight == 1.0  # the default
    result = train(cfg, room)
    assert result.counters["frames"] == 800  # 8 rooms x 4 steps per batch, x 25
    rows = list(csv.DictReader((tmp_path / "run" / "metrics.csv").open()))
    assert np.isfinite(float(rows[-1]["margin_loss"])) and float(rows[-1]["margin_loss"]) >= 0
    geo = RoomEnv(room, batch_size=[1]).geometry
    cells = {tuple((geo.cell_of(*r[:2]), geo.cell_of(*r[2:])) for r in s) for s in CANDIDATES}
    demo = [
        tuple(zip(s.tolist(), g.tolist(), strict=True))
        for n, starts, goals in drawn
        if n == 2
        for s, g in zip(starts, goals, strict=True)
    ]
    assert demo and set(demo) <= cells


@pytest.mark.parametrize(
    "content, message",
    [
        (None, "No such file or directory"),
        ("{not json", "Expecting property name"),
        (json.dumps({"sets": [[1.0, 2.0]]}), "expected endpoint sets of shape [S, X, 4]"),
        (
            json.dumps([CANDIDATES[0], [[1.25, 0.35, 1.45, 0.35], *CANDIDATES[0][1:]]]),
            "endpoint set 1, robot 0: start (1.25, 0.35) is not in the start band",
        ),
    ],
)
def test_train_cli_refuses_a_bad_endpoints_file(
    room: RoomConfig,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    restore_signals: None,
    content: str | None,
    message: str,
) -> None:
    (tmp_path / "room.toml").write_text(ROOM_TOML)
    path = tmp_path / "sets.json"
    if content is not None:
        path.write_text(content)
    code = tr_main(
        [
            "--config",
            str(tmp_path / "room.toml"),
            "--endpoints",
            str(path),
            "--frames",
            "64",
            "--envs",
            "4",
            "--warmup-frames",
            "32",
            "--out",
            str(tmp_path / "run"),
            "--no-progress",
            "--eval-episodes",
            "0",
        ]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert f"risnoma train: --endpoints {path}: " in err and message in err and "Traceback" not in err
    assert not (tmp_path / "run" / "checkpoint").exists()  # refused before training


def test_explore_flag_is_checked(tmp_path: Path, restore_signals: None, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        tr_main(["--explore", "greedy", "--out", str(tmp_path / "run")])
    assert exc.value.code == 2 and "greedy" in capsys.readouterr().err


def test_n_step_returns_reach_the_updates(room: RoomConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`--n-steps 3`: the learner's rooms and the planner's go through the n-step window; the
    batches the learner trains on hold transitions spanning 1 to 3 steps, demonstrations among them."""
    from risnoma.learner.loss import Learner

    seen: list[torch.Tensor] = []
    demos: list[torch.Tensor] = []
    update = Learner.update

    def spy(self: Learner, batch):  # type: ignore[no-untyped-def]
        seen.append(batch["steps_to_next_obs"].clone())
        demos.append(batch["demo"].clone())
        return update(self, batch)

    monkeypatch.setattr(Learner, "update", spy)
    cfg = _cfg(tmp_path / "run", frames=800, demo_envs=2)
    cfg.learner = LearnerConfig(algo="d3qn", hidden=(128, 128), lr=1e-3, n_steps=3)
    result = train(cfg, room)
    assert result.counters["frames"] == 800 and seen
    steps = torch.cat(seen)
    assert int(steps.min()) >= 1 and int(steps.max()) == 3
    assert bool(torch.cat(demos).any()) and not bool(torch.cat(demos).all())


def test_without_config_train_learns_with_the_system_defaults(tmp_path: Path) -> None:
    """`risnoma train` alone reads deploy/local.toml's [learner] and [replay] (what `up` trains with);
    --config names another file, whose tables then rule, and flags override either."""
    import tomllib

    from risnoma.deploy.up_config import DEFAULT_CONFIG
    from risnoma.learner.train import _defaults_from_file

    system = tomllib.loads(DEFAULT_CONFIG.read_text())
    alone = _defaults_from_file([])
    assert alone.config == DEFAULT_CONFIG
    assert alone.learner.cell_embedding == system["learner"]["cell_embedding"] > 0
    assert alone.learner.n_steps == system["learner"]["n_steps"]
    assert alone.replay.batch_size == system["replay"]["batch_size"]
    (tmp_path / "room.toml").write_text(ROOM_TOML)
    other = _defaults_from_file(["--config", str(tmp_path / "room.toml")])
    assert other.config == tmp_path / "room.toml" and other.learner == LearnerConfig(hidden=(32,))
