"""`risnoma evaluate --diagnose` (learner/diagnose.py): the swapped rollouts stand where the rollouts
they replay stand, the gaps are the differences of the reported means, Q against the returns."""

from __future__ import annotations

import json
import signal
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from risnoma.actors.room import RoomEnv
from risnoma.actors.room.policies import RateAwarePolicy
from risnoma.learner import diagnose as dg
from risnoma.learner import evaluate as ev
from risnoma.learner.checkpoint import save_checkpoint
from risnoma.learner.loss import Learner
from risnoma.policy.actions import indices_from_one_hot, one_hot_from_indices
from risnoma.policy.config import LearnerConfig
from risnoma.policy.room_config import RoomConfig

# M = 2 sub-surfaces (the allocator's codebook 64, not 4096) and short episodes: the same code
# paths as the default room at a tenth of its time.
ROOM = RoomConfig(elements=10, start_band=((1.0, 3.5), (1.0, 1.4)), goal_band=((1.0, 3.5), (0.0, 0.5)))
PHASE, MOVE, POWER = dg._branches(ROOM)
SEED = 0


@pytest.fixture(autouse=True, scope="module")
def _restore_signals() -> Iterator[None]:
    """`evaluate.main` installs SIGINT/SIGTERM handlers (bus.role.process); give pytest its own back."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    for sig, handler in saved.items():
        signal.signal(sig, handler)


@pytest.fixture(scope="module")
def learner() -> Learner:
    return Learner(LearnerConfig(hidden=(32,)), ROOM.obs_dim, ROOM.nvec, seed=0)


@pytest.fixture(scope="module")
def sets() -> np.ndarray:
    return RoomEnv(ROOM, [1], seed=3).draw_endpoint_sets(3)


@pytest.fixture(scope="module")
def env(sets: np.ndarray) -> RoomEnv:
    env = RoomEnv(ROOM, [len(sets)], seed=SEED)
    env.assign_endpoints(sets)
    return env


@pytest.fixture(scope="module")
def learned(env: RoomEnv, learner: Learner) -> dg._Rollout:
    return dg._rollout(env, learner.act, SEED)


@pytest.fixture(scope="module")
def planner(env: RoomEnv) -> dg._Rollout:
    return dg._rollout(env, RateAwarePolicy(ROOM).bind(env), SEED)


@pytest.fixture(scope="module")
def doc(env: RoomEnv, learner: Learner, sets: np.ndarray) -> dict:
    return dg.diagnose(ROOM, learner, sets, seed=SEED, env=env)


def test_learned_moves_with_best_allocation_keep_the_cells_and_gain_rate(env: RoomEnv, learned: dg._Rollout) -> None:
    allocation, phases, _ = dg._best_allocations(env, learned)
    hybrid = dg._rollout(env, dg._Replay(ROOM.nvec, learned.actions[..., MOVE], allocation), SEED)
    phased = dg._rollout(env, dg._Replay(ROOM.nvec, learned.actions[..., MOVE], phases), SEED)
    for swap in (hybrid, phased):
        assert torch.equal(swap.cells, learned.cells)  # the learned moves, step by step
        assert torch.equal(swap.live, learned.live) and torch.equal(swap.refused, learned.refused)
        assert torch.equal(swap.actions[..., MOVE], learned.actions[..., MOVE])
    assert torch.equal(phased.actions[..., POWER], learned.actions[..., POWER])  # the learned powers kept
    live = learned.live
    assert bool((hybrid.sum_rate[live] >= phased.sum_rate[live] - 1e-5).all())  # no step loses rate ...
    assert bool((phased.sum_rate[live] >= learned.sum_rate[live] - 1e-5).all())  # ... to either
    assert (hybrid.per_episode("sum_rate") > learned.per_episode("sum_rate")).all()  # an untrained allocation loses


def test_planner_moves_with_learned_allocation_follow_the_planner(
    env: RoomEnv, learner: Learner, planner: dg._Rollout
) -> None:
    live_planner = RateAwarePolicy(ROOM).bind(env)
    replay = dg._Replay(ROOM.nvec, planner.actions[..., MOVE], dg._learned_allocation(learner, ROOM))
    asked: list[torch.Tensor] = []

    def both(td):  # the planner asked on this rollout's own states picks the moves replayed
        asked.append(live_planner(td.clone())["action"])
        return replay(td)

    swap = dg._rollout(env, both, SEED)
    assert torch.equal(swap.cells, planner.cells)
    assert len(asked) == len(swap.actions)
    for step, action in enumerate(asked):
        rooms = swap.live[step]
        picked = indices_from_one_hot(action, ROOM.nvec)[:, MOVE]
        assert torch.equal(picked[rooms], swap.actions[step][:, MOVE][rooms])
    allocation = torch.cat([swap.actions[..., PHASE], swap.actions[..., POWER]], -1)
    planned = torch.cat([planner.actions[..., PHASE], planner.actions[..., POWER]], -1)
    assert not torch.equal(allocation, planned)  # the network's phases and powers, not the planner's


def test_diagnosis_numbers_are_the_rollouts_differences(
    doc: dict, env: RoomEnv, learner: Learner, sets: np.ndarray
) -> None:
    for key in ("learned", "learned_moves_best_allocation", "planner_moves_learned_allocation", "rate_aware"):
        assert doc[key] == pytest.approx(np.mean(doc["episodes"][key]))
    assert doc["allocation_gap"] == pytest.approx(doc["learned_moves_best_allocation"] - doc["learned"])
    assert doc["path_gap"] == pytest.approx(doc["rate_aware"] - doc["learned_moves_best_allocation"])
    assert doc["allocation_gap"] + doc["path_gap"] == pytest.approx(doc["rate_aware"] - doc["learned"])
    assert doc["allocation_gap"] > 0
    # the phases' part: the learned moves and powers with the best phases, between learned and best allocation
    assert doc["learned"] <= doc["learned_moves_best_phases"] <= doc["learned_moves_best_allocation"] + 1e-6
    assert doc["phase_gap"] == pytest.approx(doc["learned_moves_best_phases"] - doc["learned"])
    assert doc["phase_gap"] + doc["power_gap"] == pytest.approx(doc["allocation_gap"])
    assert 0.0 <= doc["phase_agreement"] <= 1.0
    # the learned and rate-aware rollouts are evaluate's own (its table's numbers)
    for name, key in (("learned", "learned"), ("rate-aware", "rate_aware")):
        reports = ev.evaluate_policy(ROOM, name, sets, learner, seed=SEED, env=env)
        assert doc["episodes"][key] == pytest.approx([r.sum_rate for r in reports], rel=1e-5)
        assert doc["qos"][key] == pytest.approx(np.mean([r.qos_violations for r in reports]))
        assert doc["refused"][key] == pytest.approx(np.mean([r.refused for r in reports]))
        share = doc["refused"][f"{key}_step_share"]
        assert 0.0 <= share <= 1.0 and (share > 0) == any(r.refused for r in reports)


def test_q_vs_return_bins_cover_every_step_once(doc: dict, learned: dg._Rollout) -> None:
    bins = doc["q_vs_return"]
    assert sum(b["count"] for b in bins) == int(learned.live.sum())
    edges = [tuple(map(int, b["steps"].split("-"))) for b in bins]
    assert edges[0][0] == 0 and edges[-1][1] == int(learned.live.sum(0).max()) - 1
    assert all(hi + 1 == lo for (_, hi), (lo, _) in zip(edges, edges[1:], strict=False))
    for b in bins:
        assert np.isfinite([b["q"], b["return"]]).all() and b["error"] == pytest.approx(b["q"] - b["return"])


def test_q_is_the_greedy_networks_chosen_joint_value(env: RoomEnv, learner: Learner, learned: dg._Rollout) -> None:
    env.set_seed(SEED)
    td = env.reset()
    values = learner._target_net(td["observation"], td["action_mask"])  # greedy_net = "target"
    chosen = (values * one_hot_from_indices(learned.actions[0], ROOM.nvec)).sum(-1)
    assert torch.allclose(learned.q[0], chosen)


def test_discounted_returns_by_hand() -> None:
    assert dg.discounted_returns([1.0, 2.0, 3.0], 0.5) == pytest.approx([1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3])
    assert dg.discounted_returns([-10.0], 0.9) == pytest.approx([-10.0])
    assert len(dg.discounted_returns([], 0.9)) == 0


def test_q_vs_return_by_hand() -> None:
    bins = dg.q_vs_return(
        [np.array([1.0, 2.0, 3.0]), np.array([4.0])], [np.array([0.0, 0.0, 1.0]), np.array([2.0])], width=2
    )
    assert [b["steps"] for b in bins] == ["0-1", "2-2"] and [b["count"] for b in bins] == [3, 1]
    assert bins[0]["q"] == pytest.approx(7 / 3) and bins[0]["return"] == pytest.approx(2 / 3)
    assert bins[1]["error"] == pytest.approx(2.0)


def test_diagnose_needs_a_checkpoint(capsys: pytest.CaptureFixture[str]) -> None:
    assert ev.main(["--diagnose", "--policy", "rate-aware"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "risnoma evaluate: --diagnose needs --checkpoint PATH"


def test_evaluate_cli_diagnose(tmp_path: Path, learner: Learner, capsys: pytest.CaptureFixture[str]) -> None:
    save_checkpoint(tmp_path / "checkpoint", learner, room=ROOM)
    code = ev.main(
        [
            "--checkpoint",
            str(tmp_path / "checkpoint"),
            "--diagnose",
            "--episodes",
            "2",
            "--seed",
            "3",
            "--json",
            "--out",
            str(tmp_path / "eval"),
        ]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["learned", "diagnosis"]
    diagnosis = out["diagnosis"]
    assert diagnosis["learned"] == pytest.approx(out["learned"]["mean"]["sum_rate"], rel=1e-5)
    assert set(diagnosis) >= {
        "learned",
        "learned_moves_best_allocation",
        "planner_moves_learned_allocation",
        "rate_aware",
        "allocation_gap",
        "phase_gap",
        "power_gap",
        "phase_agreement",
        "path_gap",
        "qos",
        "refused",
        "q_vs_return",
    }
    report = json.loads((tmp_path / "eval" / "report.json").read_text())
    assert report["diagnosis"] == diagnosis and "diagnosis" not in report["policies"]
