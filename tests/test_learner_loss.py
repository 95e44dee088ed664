"""The D3QN loss equals its formula on a hand-computed batch; the network's sums are the joint Q."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from risnoma.learner.loss import Learner
from risnoma.policy.config import LearnerConfig
from risnoma.policy.network import BranchingQNet

NVEC = (3, 2)


def _two_transitions() -> TensorDict:
    """Two transitions by hand: the second is terminal; masks forbid some choices at s'."""
    return TensorDict(
        {
            "observation": torch.tensor([[0.1, -0.2, 0.3, 0.0], [0.5, 0.4, -0.1, 0.2]]),
            "action_mask": torch.ones(2, 5, dtype=torch.bool),
            "action": torch.tensor([[0, 1, 0, 1, 0], [0, 0, 1, 0, 1]]),
            "priority_weight": torch.tensor([1.0, 0.25]),
            "next": {
                "observation": torch.tensor([[0.2, 0.1, -0.3, 0.4], [-0.5, 0.0, 0.1, 0.3]]),
                "action_mask": torch.tensor([[True, False, True, True, True], [True, True, False, True, True]]),
                "reward": torch.tensor([[1.5], [-0.5]]),
                "done": torch.tensor([[False], [True]]),
                "terminated": torch.tensor([[False], [True]]),
            },
        },
        batch_size=[2],
    )


def _perturb(learner: Learner, scale: float = 1.0) -> None:
    """Move the online network away from the target (seeded), so double and plain targets differ."""
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in learner.net.parameters():
            p.add_(scale * torch.randn(p.shape, generator=gen))


def _q(net: BranchingQNet, params: dict[str, torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
    """Per-branch values from explicit parameters, written out layer by layer."""
    z = torch.relu(obs @ params["trunk.0.weight"].T + params["trunk.0.bias"])
    a = z @ params["heads.weight"].T + params["heads.bias"]
    if not net.dueling:
        return a
    v = z @ params["value.weight"].T + params["value.bias"]
    parts = [p - p.mean(-1, keepdim=True) + v / len(NVEC) for p in a.split(list(NVEC), -1)]
    return torch.cat(parts, -1)


def _pick(q: torch.Tensor, index: list[int]) -> float:
    """Sum over branches of the entry chosen in each branch."""
    parts = q.split(list(NVEC), -1)
    return float(sum(part[i] for part, i in zip(parts, index, strict=True)))


def _masked_argmax(q: torch.Tensor, mask: torch.Tensor) -> list[int]:
    return [
        int(torch.where(m, p, -torch.inf).argmax())
        for p, m in zip(q.split(list(NVEC)), mask.split(list(NVEC)), strict=True)
    ]


@pytest.mark.parametrize("algo", ["d3qn", "double", "dueling", "dqn"])
def test_loss_matches_hand_computation(algo: str) -> None:
    cfg = LearnerConfig(algo=algo, hidden=(6,), gamma=0.9, loss_function="l2")
    learner = Learner(cfg, obs_dim=4, nvec=NVEC, seed=3)
    target = {k: v.clone() for k, v in learner.net.state_dict().items()}
    _perturb(learner)
    online = {k: v.clone() for k, v in learner.net.state_dict().items()}
    batch = _two_transitions()
    loss = float(learner.loss(batch.clone())["loss"].detach())

    losses, weights = [], [1.0, 0.25]
    for i in range(2):
        taken = [int(p.argmax()) for p in batch["action"][i].split(list(NVEC))]
        pred = _pick(_q(learner.net, online, batch["observation"][i]), taken)
        nxt, mask = batch["next", "observation"][i], batch["next", "action_mask"][i]
        q_target = _q(learner.net, target, nxt)
        chooser = _q(learner.net, online, nxt) if cfg.double else q_target
        bootstrap = _pick(q_target, _masked_argmax(chooser, mask))
        done = bool(batch["next", "terminated"][i])
        y = float(batch["next", "reward"][i]) + 0.9 * (0.0 if done else bootstrap)
        losses.append((pred - y) ** 2)
    expected = sum(w * sq for w, sq in zip(weights, losses, strict=True)) / sum(weights)
    assert loss == pytest.approx(expected, rel=1e-5)


def test_n_step_targets_bootstrap_with_gamma_to_the_k() -> None:
    """A transition spanning k steps ("steps_to_next_obs"): target r + gamma^k (1 - terminated) V'."""
    cfg = LearnerConfig(algo="d3qn", hidden=(6,), gamma=0.9, loss_function="l2")
    learner = Learner(cfg, obs_dim=4, nvec=NVEC, seed=3)
    target = {k: v.clone() for k, v in learner.net.state_dict().items()}
    _perturb(learner)
    online = {k: v.clone() for k, v in learner.net.state_dict().items()}
    batch = _two_transitions()
    batch["next", "terminated"] = torch.zeros(2, 1, dtype=torch.bool)  # both bootstrap
    batch["steps_to_next_obs"] = torch.tensor([3, 1])
    _, td = learner.loss_value(batch.clone())
    for i, k in enumerate((3, 1)):
        taken = [int(p.argmax()) for p in batch["action"][i].split(list(NVEC))]
        pred = _pick(_q(learner.net, online, batch["observation"][i]), taken)
        nxt, mask = batch["next", "observation"][i], batch["next", "action_mask"][i]
        bootstrap = _pick(_q(learner.net, target, nxt), _masked_argmax(_q(learner.net, online, nxt), mask))
        y = float(batch["next", "reward"][i]) + 0.9**k * bootstrap
        assert float(td[i]) == pytest.approx(pred - y, rel=1e-5)


def test_double_and_plain_targets_differ() -> None:
    """The hand batch distinguishes the two targets (else the test above could not fail)."""
    values = {}
    for algo in ("dqn", "double"):
        learner = Learner(LearnerConfig(algo=algo, hidden=(6,), loss_function="l2"), 4, NVEC, seed=3)
        _perturb(learner)
        values[algo] = float(learner.loss(_two_transitions())["loss"].detach())
    assert values["dqn"] != pytest.approx(values["double"], rel=1e-4)


def test_dueling_branch_values_sum_to_joint_q() -> None:
    net = BranchingQNet(4, NVEC, (8,), dueling=True)
    obs = torch.randn(5, 4)
    q = net.q_values(obs)
    z = net.trunk(obs)
    v, a = net.value(z).squeeze(-1), net.heads(z)
    a0, a1 = a.split(list(NVEC), -1)
    joint = v + (a0[:, 2] - a0.mean(-1)) + (a1[:, 0] - a1.mean(-1))
    q0, q1 = q.split(list(NVEC), -1)
    torch.testing.assert_close(q0[:, 2] + q1[:, 0], joint)


def test_update_writes_priorities_and_counts() -> None:
    learner = Learner(LearnerConfig(hidden=(6,), loss_function="l2"), 4, NVEC)
    batch = _two_transitions()
    initial = learner.priorities(batch.clone())
    metrics = learner.update(batch)
    torch.testing.assert_close(batch["priority"], initial)  # computed before the step
    assert learner.updates == 1
    assert set(metrics) >= {"loss", "td_abs", "grad_norm"}
    torch.testing.assert_close(batch["priority"] ** 2, batch["td_error"].reshape(2))


@pytest.mark.parametrize("interval", [1, 3])
def test_hard_update_copies_every_interval(interval: int) -> None:
    learner = Learner(LearnerConfig(target_update="hard", hard_interval=interval, hidden=(6,)), 4, NVEC)
    target = learner.loss.target_value_network_params
    copies = []
    for _ in range(6):
        before = target.clone()
        learner.update(_two_transitions())
        copies.append(
            not all(
                torch.equal(a, b) for a, b in zip(before.values(True, True), target.values(True, True), strict=True)
            )
        )
    assert copies == [(k + 1) % interval == 0 for k in range(6)]


# ---- DQfD's large-margin loss on demonstrations (`[learner] demo_weight`) ----


def test_margin_loss_by_hand() -> None:
    """Per branch max_a (q + margin [a != a_E]) - q(a_E), summed over branches, mean over the
    demonstrations; other rows and branches whose demonstrated choice is masked count nothing."""
    learner = Learner(LearnerConfig(hidden=(8,), demo_weight=1.0, demo_margin=0.5), 4, NVEC)
    values = torch.tensor(
        [
            [
                1.0,
                2.0,
                0.0,
                3.0,
                0.0,
            ],  # demo picks 0 | 1: branch 0: max(1, 2.5, 0.5) - 1 = 1.5; branch 1: max(3.5, 0) - 0 = 3.5
            [5.0, 0.0, 0.0, 1.0, 0.9],  # demo picks 0 | 0: 5 beats every other by > 0.5 -> 0; 1 vs 0.9 + 0.5 -> 0.4
            [0.0, 9.0, 0.0, 0.0, 0.0],  # not a demonstration
            [-1e9, 1.0, 2.0, 1.0, 0.0],  # demo picks the masked 0 in branch 0 (left out) | 0: max(1, 0.5) - 1 = 0
        ]
    )
    action = torch.tensor([[1, 0, 0, 0, 1], [1, 0, 0, 1, 0], [1, 0, 0, 1, 0], [1, 0, 0, 1, 0]])
    demo = torch.tensor([True, True, False, True])
    got = learner.margin_loss(values, action, demo)
    torch.testing.assert_close(got, torch.tensor((1.5 + 3.5 + 0.4 + 0.0) / 3))
    assert float(learner.margin_loss(values, action, torch.zeros(4, dtype=torch.bool))) == 0.0


def test_demonstrations_add_the_margin_loss_only_when_weighted() -> None:
    batch = _two_transitions()
    batch["demo"] = torch.tensor([True, False])
    plain = Learner(LearnerConfig(hidden=(8,), demo_weight=0.0), 4, NVEC, seed=3)
    dqfd = Learner(LearnerConfig(hidden=(8,), demo_weight=2.0), 4, NVEC, seed=3)
    loss_plain, td_plain = plain.loss_value(batch.clone())
    loss_dqfd, td_dqfd = dqfd.loss_value(batch.clone())
    assert dqfd.last_margin is not None and plain.last_margin is None
    torch.testing.assert_close(loss_dqfd, loss_plain + 2.0 * dqfd.last_margin)
    torch.testing.assert_close(td_dqfd, td_plain)  # priorities stay the TD error's
    assert "margin_loss" in dqfd.update(batch.clone()) and "margin_loss" not in plain.update(batch.clone())


def test_the_margin_loss_teaches_the_demonstrated_action() -> None:
    """Trained on two demonstrations (rewards 0: nothing but the margin prefers one choice), the
    greedy action becomes the demonstrator's in every branch."""
    batch = _two_transitions()
    batch["next", "reward"] = torch.zeros(2, 1)
    batch["demo"] = torch.tensor([True, True])
    learner = Learner(LearnerConfig(hidden=(16,), demo_weight=1.0, lr=1e-2), 4, NVEC, seed=0)
    for _ in range(300):
        learner.update(batch.clone())
    greedy = learner.policy(batch.select("observation", "action_mask").clone())["action"]
    assert torch.equal(greedy.bool(), batch["action"].bool())


def test_demonstrations_priority_bonus_is_added_to_their_priorities_only() -> None:
    """`demo_priority` (DQfD's epsilon_d): the priorities an update writes back are |TD error| on
    the agent's rows and |TD error| + bonus on the demonstrations'."""
    batch = _two_transitions()
    batch["demo"] = torch.tensor([True, False])
    plain = Learner(LearnerConfig(hidden=(8,), demo_priority=0.0), 4, NVEC, seed=3)
    bonus = Learner(LearnerConfig(hidden=(8,), demo_priority=1.5), 4, NVEC, seed=3)
    a, b = batch.clone(), batch.clone()
    plain.update(a)
    bonus.update(b)
    torch.testing.assert_close(b["priority"], a["priority"] + torch.tensor([1.5, 0.0]))
    no_flag = batch.clone().exclude("demo")
    bonus2 = Learner(LearnerConfig(hidden=(8,), demo_priority=1.5), 4, NVEC, seed=3)
    bonus2.update(no_flag)
    torch.testing.assert_close(no_flag["priority"], a["priority"])  # no flag, no bonus


@pytest.mark.parametrize("field", ["demo_weight", "demo_margin", "demo_priority"])
def test_negative_demo_settings_are_refused(field: str) -> None:
    with pytest.raises(ValueError, match=field):
        LearnerConfig(**{field: -0.1})


# ---- BDQ's per-branch loss (`[learner] branch_loss = "bdq"`) ----


@pytest.mark.parametrize("algo", ["d3qn", "dqn"])
def test_bdq_loss_regresses_each_branch_on_the_target(algo: str) -> None:
    """mean_d (D q_d(s, a_d) - y)^2, weighted over the batch, y the joint loss's own target; the TD
    errors (the priorities) stay the joint Q's."""
    cfg = LearnerConfig(algo=algo, hidden=(6,), gamma=0.9, loss_function="l2", branch_loss="bdq")
    learner = Learner(cfg, obs_dim=4, nvec=NVEC, seed=3)
    joint = Learner(LearnerConfig(algo=algo, hidden=(6,), gamma=0.9, loss_function="l2"), 4, NVEC, seed=3)
    for one in (learner, joint):
        _perturb(one)
    batch = _two_transitions()
    loss, td = learner.loss_value(batch.clone())
    _, td_joint = joint.loss_value(batch.clone())
    _, y = joint.chosen_and_target(batch.clone())
    online = {k: v.clone() for k, v in learner.net.state_dict().items()}
    losses = []
    for i in range(2):
        q = _q(learner.net, online, batch["observation"][i])
        taken = [int(p.argmax()) for p in batch["action"][i].split(list(NVEC))]
        per_branch = [float(part[a]) * len(NVEC) for part, a in zip(q.split(list(NVEC)), taken, strict=True)]
        losses.append(sum((b - float(y[i])) ** 2 for b in per_branch) / len(NVEC))
    expected = (1.0 * losses[0] + 0.25 * losses[1]) / 1.25
    assert float(loss) == pytest.approx(expected, rel=1e-5)
    torch.testing.assert_close(td, td_joint)
    assert float(loss) != pytest.approx(float(joint.loss_value(batch.clone())[0]), rel=1e-3)


def test_an_unknown_branch_loss_is_refused() -> None:
    with pytest.raises(ValueError, match="branch_loss"):
        LearnerConfig(branch_loss="mean")  # type: ignore[arg-type]
