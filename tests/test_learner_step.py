"""The learner's step in tensor ops is torchrl's `DQNLoss`: the same loss, gradients and TD errors
on the same batch (every algo, loss function, with and without importance weights, on ties, zero
networks, fully masked branches and terminal steps), and the same targets after soft and hard
target updates."""

from __future__ import annotations

import copy

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torchrl.objectives import SoftUpdate

from risnoma.learner.loss import FlatSoftUpdate, Learner
from risnoma.learner.synthetic import random_batch
from risnoma.policy.config import ALGOS, LearnerConfig

OBS = 6


def _batch(nvec: tuple[int, ...], seed: int, weights: bool, dead_branch: bool, p_done: float = 0.3):
    gen = torch.Generator().manual_seed(seed)
    batch = random_batch(32, nvec, OBS, p_done=p_done, generator=gen)
    if weights:
        batch["priority_weight"] = torch.rand(32, generator=gen) + 0.05
    if dead_branch:  # nothing allowed in the first branch at s' for half the batch: the network opens it
        batch["next", "action_mask"][:16, : nvec[0]] = False
    return batch


def _reference(learner: Learner, batch) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """torchrl's DQNLoss on a copy of `batch`: loss, squared TD error [B, 1], gradients."""
    work = batch.clone()
    learner.optimizer.zero_grad(set_to_none=True)
    loss = learner.loss(work)["loss"]
    loss.backward()
    grads = [p.grad.clone() for p in learner._params]
    return loss.detach(), work["td_error"], grads


def _fast(learner: Learner, batch) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    learner.optimizer.zero_grad(set_to_none=True)
    loss, td = learner.loss_value(batch.clone())
    loss.backward()
    grads = [p.grad.clone() for p in learner._params]
    return loss.detach(), td.square().unsqueeze(-1), grads


def _assert_same(learner: Learner, batch) -> None:
    ref_loss, ref_td, ref_grads = _reference(learner, batch)
    loss, td, grads = _fast(learner, batch)
    assert torch.allclose(loss, ref_loss, rtol=1e-6, atol=1e-7), (float(loss), float(ref_loss))
    assert td.shape == ref_td.shape
    assert torch.allclose(td, ref_td, rtol=1e-6, atol=1e-6)
    for g, ref in zip(grads, ref_grads, strict=True):
        assert torch.allclose(g, ref, rtol=1e-5, atol=1e-7)


def _perturb(learner: Learner, seed: int) -> None:
    """Online away from target, so the double and plain targets differ."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in learner.net.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=gen))


@pytest.mark.parametrize("algo", sorted(ALGOS))
@pytest.mark.parametrize("loss_function", ["smooth_l1", "l2", "l1"])
@pytest.mark.parametrize("weights", [True, False])
def test_step_equals_dqnloss(algo: str, loss_function: str, weights: bool) -> None:
    nvec = (4, 3, 2)
    learner = Learner(LearnerConfig(algo=algo, hidden=(16, 16), loss_function=loss_function), OBS, nvec, seed=1)
    _perturb(learner, 2)
    _assert_same(learner, _batch(nvec, 3, weights, dead_branch=False))


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    nvec=st.lists(st.integers(1, 5), min_size=1, max_size=4).map(tuple),
    algo=st.sampled_from(sorted(ALGOS)),
    zero=st.booleans(),
    dead_branch=st.booleans(),
    p_done=st.sampled_from([0.0, 0.5, 1.0]),
)
def test_step_equals_dqnloss_on_degenerate_inputs(seed, nvec, algo, zero, dead_branch, p_done) -> None:
    """Zero networks (every value ties: both take the lowest index), branches with nothing allowed,
    batches all terminal or none, branches of one choice."""
    learner = Learner(LearnerConfig(algo=algo, hidden=(8,)), OBS, nvec, seed=seed)
    if zero:
        with torch.no_grad():
            for p in learner.loss.parameters():
                p.zero_()
            learner.loss.target_value_network_params.zero_()
    else:
        _perturb(learner, seed + 1)
    _assert_same(learner, _batch(nvec, seed, weights=seed % 2 == 0, dead_branch=dead_branch, p_done=p_done))


@pytest.mark.parametrize("target_update", ["soft", "hard"])
def test_targets_follow_the_updaters(target_update: str) -> None:
    """After updates (soft: every step; hard: a copy every 3), the step's target network is the
    loss's target parameters: both give the same loss and gradients."""
    nvec = (4, 3)
    cfg = LearnerConfig(hidden=(16,), target_update=target_update, hard_interval=3, tau=0.2, lr=1e-2)
    learner = Learner(cfg, OBS, nvec, seed=0)
    for i in range(7):
        learner.update(_batch(nvec, 10 + i, weights=True, dead_branch=False))
        _assert_same(learner, _batch(nvec, 100 + i, weights=True, dead_branch=False))
    online = torch.cat([p.flatten() for p in learner.net.parameters()])
    target = torch.cat([p.flatten() for p in learner._target_net.parameters()])
    assert not torch.equal(online, target)  # the target lags: not the online network itself


def test_flat_soft_update_is_torchrls_soft_update() -> None:
    """One foreach lerp gives exactly SoftUpdate's nested-TensorDict lerp."""
    learner = Learner(LearnerConfig(hidden=(16,), tau=0.05), OBS, (3, 2), seed=0)
    twin = copy.deepcopy(learner.loss)
    flat, plain = FlatSoftUpdate(learner.loss, tau=0.05), SoftUpdate(twin, tau=0.05)  # each copies online to target
    _perturb(learner, 5)
    twin.load_state_dict(learner.loss.state_dict())  # the same moved online network in both
    for _ in range(4):
        flat.step()
        plain.step()
    got = learner.loss.target_value_network_params.flatten_keys(".")
    want = twin.target_value_network_params.flatten_keys(".")
    assert set(got.keys()) == set(want.keys())
    for key in got.keys():
        assert torch.equal(got[key], want[key]), key
    moved = learner.loss.value_network_params.flatten_keys(".")
    assert not torch.equal(got["module.0.module.heads.weight"], moved["module.0.module.heads.weight"])


def test_update_trains_like_the_reference_step() -> None:
    """Twenty updates of the step and of DQNLoss + for-loop Adam + SoftUpdate from the same start
    end at the same parameters (up to the fused kernel's rounding)."""
    nvec = (4, 3, 2)
    cfg = LearnerConfig(hidden=(16, 16), lr=1e-2)
    fast, ref = Learner(cfg, OBS, nvec, seed=4), Learner(cfg, OBS, nvec, seed=4)
    ref_opt = torch.optim.Adam(ref.loss.parameters(), lr=cfg.lr)
    ref_soft = SoftUpdate(ref.loss, tau=cfg.tau)
    for i in range(20):
        batch = _batch(nvec, 50 + i, weights=True, dead_branch=i % 3 == 0)
        fast.update(batch.clone())
        loss = ref.loss(batch.clone())["loss"]
        ref_opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(ref._params, cfg.grad_clip)
        ref_opt.step()
        ref_soft.step()
    for a, b in zip(fast.net.parameters(), ref.net.parameters(), strict=True):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6)
    got = fast.loss.target_value_network_params.flatten_keys(".")
    want = ref.loss.target_value_network_params.flatten_keys(".")
    for key in got.keys():
        assert torch.allclose(got[key], want[key], rtol=1e-4, atol=1e-6), key


def _greedy_of(net: torch.nn.Module, batch) -> torch.Tensor:  # type: ignore[no-untyped-def]
    """The per-branch argmax of `net`'s masked values: what a greedy policy by `net` picks."""
    from risnoma.policy.network import BranchArgmax

    return BranchArgmax(net.nvec)(net(batch["observation"], batch["action_mask"]))


@pytest.mark.parametrize("greedy_net", ["target", "online"])
def test_the_greedy_policy_acts_with_the_network_named(greedy_net: str) -> None:
    """`Learner.act` picks by the target network (the default) or the online one; after updates
    the two disagree on some states, so acting with the other network fails this."""
    nvec = (4, 3, 3)
    learner = Learner(LearnerConfig(hidden=(16,), tau=0.05, lr=5e-2, greedy_net=greedy_net), OBS, nvec, seed=0)
    for i in range(30):
        learner.update(_batch(nvec, 10 + i, weights=False, dead_branch=False))
    states = _batch(nvec, 999, weights=False, dead_branch=True).select("observation", "action_mask")
    acted = learner.act(states.clone())["action"]
    by_target, by_online = _greedy_of(learner._target_net, states), _greedy_of(learner.net, states)
    assert not torch.equal(by_target, by_online)  # the two networks differ here: the test can tell
    assert torch.equal(acted, by_target if greedy_net == "target" else by_online)


def test_a_snapshot_holds_both_networks(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A snapshot read back acts as the learner that wrote it did, by either network."""
    from risnoma.learner.checkpoint import learner_from_snapshot, read_snapshots, write_snapshot

    nvec = (4, 3)
    learner = Learner(LearnerConfig(hidden=(16,), tau=0.05, lr=5e-2), OBS, nvec, seed=0)
    for i in range(20):
        learner.update(_batch(nvec, 10 + i, weights=False, dead_branch=False))
    write_snapshot(tmp_path, learner, {"time": 1.0})
    [(meta, tensors)] = read_snapshots(tmp_path)
    assert meta["updates"] == 20 and meta["time"] == 1.0
    states = _batch(nvec, 999, weights=False, dead_branch=True).select("observation", "action_mask")
    for which, net in (("target", learner._target_net), ("online", learner.net)):
        back = learner_from_snapshot(meta, tensors, greedy_net=which)
        assert torch.equal(back.act(states.clone())["action"], _greedy_of(net, states)), which
    assert learner_from_snapshot(meta, tensors).cfg.greedy_net == "target"  # the writer's choice by default


@pytest.mark.parametrize("field", ["algo", "loss_function", "target_update", "greedy_net"])
def test_every_choice_field_is_checked_where_the_config_is_built(field: str) -> None:
    """A [learner] table or code that builds the config gets the command line's check too."""
    with pytest.raises(ValueError, match=f"{field} must be one of .*; got 'average'"):
        LearnerConfig(**{field: "average"})


def test_the_learning_rate_decays_linearly_and_a_restored_learner_goes_on_from_where_it_was() -> None:
    """`lr_decay_updates`: lr falls from `lr` to `lr * lr_final` in that many updates, then stays;
    a learner restored from a state taken half-way continues the schedule (not from the start)."""
    nvec = (4, 3)
    cfg = LearnerConfig(hidden=(16,), lr=1e-2, lr_decay_updates=10, lr_final=0.1)
    learner = Learner(cfg, OBS, nvec, seed=0)

    def lr(of: Learner) -> float:
        return float(of.optimizer.param_groups[0]["lr"])

    seen = [lr(learner)]
    for i in range(14):
        learner.update(_batch(nvec, 10 + i, weights=False, dead_branch=False))
        seen.append(lr(learner))
        if i == 4:
            tensors, meta = learner.state_tensors(), learner.state_meta()
    assert seen[:11] == pytest.approx([1e-2 * (1 - 0.09 * u) for u in range(11)])
    assert seen[11:] == pytest.approx([1e-3] * 4)
    back = Learner(cfg, OBS, nvec, seed=1)
    back.load_state(tensors, meta)
    assert lr(back) == pytest.approx(seen[5])
    back.update(_batch(nvec, 99, weights=False, dead_branch=False))
    assert lr(back) == pytest.approx(seen[6])
    assert lr(Learner(LearnerConfig(hidden=(16,), lr=1e-2), OBS, nvec)) == 1e-2  # 0: constant


@pytest.mark.parametrize(("key", "value"), [("lr_decay_updates", -1), ("lr_final", 0.0), ("lr_final", 1.5)])
def test_a_bad_learning_rate_schedule_is_refused_naming_its_key(key: str, value: float) -> None:
    with pytest.raises(ValueError, match=key):
        LearnerConfig(**{key: value})
