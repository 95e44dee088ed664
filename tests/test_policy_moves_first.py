"""`[learner] moves_first`: the phase and power heads see the moves chosen in the same step. The
moves' values do not depend on the allocation, the allocation's do depend on the moves; acting is
moves first, then the allocation at them; the cell each robot enters is the env's own next cell;
the loss trains the allocation at the stored moves and bootstraps at the moves the online argmax
took; the network travels through checkpoints; a room without room.md's branches is refused. With
`phase_alignment` each phase choice also scores its alignment with the entered cells' aligning phases;
with `allocation_reward` the allocation's advantages are also the step reward's, and learnt from it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from risnoma.actors.room import RoomEnv, random_policy
from risnoma.learner.checkpoint import load_checkpoint, save_checkpoint
from risnoma.learner.loss import Learner
from risnoma.learner.synthetic import random_batch
from risnoma.policy.actions import indices_from_one_hot
from risnoma.policy.config import LearnerConfig
from risnoma.policy.network import BranchArgmax, BranchingQNet, build_network, make_q_policy
from risnoma.policy.priorities import initial_priorities
from risnoma.policy.room_config import RoomConfig

ROOM = RoomConfig()
CFG = LearnerConfig(hidden=(16,), cell_embedding=4, moves_first=True)
X, M = ROOM.robots, ROOM.n_sub
LO = M * ROOM.n_phases  # the first move entry
HI = LO + 5 * X


def _batch(n: int, seed: int, room: RoomConfig = ROOM):
    batch = random_batch(n, room.nvec, room.obs_dim, generator=torch.Generator().manual_seed(seed))
    for key in ("observation", ("next", "observation")):
        batch[key] = batch[key].abs().clamp(max=0.999)  # positions inside the room
    return batch


def _moves(action: torch.Tensor) -> torch.Tensor:
    return indices_from_one_hot(action, ROOM.nvec)[..., M : M + X]


def _random_step(room: RoomConfig, cfg: LearnerConfig, seed: int):  # type: ignore[no-untyped-def]
    """A network of `cfg` for `room` and 32 rooms' first observations, masks and random actions."""
    net = build_network(cfg, room.obs_dim, room.nvec, room.cells)
    td = random_policy(room, seed=seed)(RoomEnv(room, batch_size=[32], seed=seed).reset())
    return net, td["observation"], td["action_mask"], td["action"]


def test_the_allocation_depends_on_the_moves_and_the_moves_on_nothing_after() -> None:
    torch.manual_seed(0)
    net = build_network(CFG, ROOM.obs_dim, ROOM.nvec, ROOM.cells)
    batch = _batch(32, 1)
    obs, mask, action = batch["observation"], batch["action_mask"], batch["action"]
    other = action.clone()
    other[:, LO:HI] = other[:, LO:HI].reshape(32, X, 5).roll(1, -1).flatten(1)  # every robot another move
    a, b = net(obs, mask, action), net(obs, mask, other)
    assert torch.equal(a[:, LO:HI], b[:, LO:HI])  # the moves' values: the same
    assert (a[:, :LO] != b[:, :LO]).any(-1).all() and (a[:, HI:] != b[:, HI:]).any(-1).all()
    additive = build_network(LearnerConfig(hidden=(16,), cell_embedding=4), ROOM.obs_dim, ROOM.nvec, ROOM.cells)
    assert torch.equal(additive(obs, mask, action), additive(obs, mask, other))  # the switch off: no dependence


def test_acting_takes_the_greedy_allowed_moves_then_the_allocation_at_them() -> None:
    torch.manual_seed(2)
    net = build_network(CFG, ROOM.obs_dim, ROOM.nvec, ROOM.cells)
    batch = _batch(64, 3)
    obs, mask = batch["observation"], batch["action_mask"]
    values = net(obs, mask)
    greedy = BranchArgmax(ROOM.nvec)(values)
    assert not (greedy.bool() & ~mask.bool()).any()  # every move it takes is allowed
    assert torch.equal(net(obs, mask, greedy), values)  # the allocation it shows is the one at its moves
    # a robot with no allowed move may take any (the mask `forward` opens is the one the moves obey)
    mask = mask.clone()
    mask[0, LO : LO + 5] = 0
    dead = net(obs, mask)
    assert (dead[0, LO : LO + 5] > -1e8).all()
    assert torch.equal(net(obs, mask, BranchArgmax(ROOM.nvec)(dead)), dead)
    mask = batch["action_mask"]
    # the moves are the best allowed ones of the move heads alone, whatever the allocation would give
    best = net(obs, mask, greedy)[:, LO:HI].reshape(64, X, 5).argmax(-1)
    assert torch.equal(best, _moves(greedy))


def test_the_cell_entered_is_the_cell_the_env_moves_the_robot_to() -> None:
    net = build_network(CFG, ROOM.obs_dim, ROOM.nvec, ROOM.cells)
    env = RoomEnv(ROOM, batch_size=[16], seed=5)
    policy = random_policy(ROOM, seed=5)
    td = env.reset()
    moved = 0
    for _ in range(12):
        td = policy(td)
        before, moves = env.pos.clone(), _moves(td["action"])
        entered = net.entered_cells(td["observation"], moves)
        td = env.step(td)["next"]
        went = env.pos != before  # a refused move leaves the robot where it was
        assert torch.equal(entered[went], env.pos[went])
        assert torch.equal(entered[moves == 2], before[moves == 2])  # stay
        moved += int(went.sum())
    assert moved > 100


def test_the_loss_trains_the_allocation_at_the_stored_moves_and_bootstraps_at_the_online_argmax() -> None:
    learner = Learner(CFG, ROOM.obs_dim, ROOM.nvec, seed=1, cells=ROOM.cells)
    batch = _batch(16, 4)
    chosen, target = learner.chosen_and_target(batch)
    net, target_net = learner.net, learner._target_net
    want = (net(batch["observation"], batch["action_mask"], batch["action"]) * batch["action"]).sum(-1)
    torch.testing.assert_close(chosen, want)
    nxt = batch["next"]
    best = BranchArgmax(ROOM.nvec)(net(nxt["observation"], nxt["action_mask"]))
    v = (target_net(nxt["observation"], nxt["action_mask"], best) * best).sum(-1)
    not_term = 1.0 - nxt["terminated"].float().squeeze(-1)
    torch.testing.assert_close(target, nxt["reward"].squeeze(-1) + CFG.gamma * not_term * v)
    batch["action"] = batch["action"].bool()  # as the replay's batches carry it
    torch.testing.assert_close(learner.chosen_and_target(batch)[0], chosen)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    learner.update(batch)
    after = net.state_dict()
    assert all((after[k] != before[k]).any() for k in ("allocation.0.weight", "heads.weight", "entered.weight"))


def test_a_checkpoint_gives_back_the_same_network(tmp_path: Path) -> None:
    learner = Learner(CFG, ROOM.obs_dim, ROOM.nvec, seed=6, cells=ROOM.cells)
    batch = _batch(16, 7)
    learner.update(batch)
    back, _ = load_checkpoint(save_checkpoint(tmp_path / "ckpt", learner, room=ROOM))
    assert back.cfg.moves_first and back.net.allocation is not None
    obs, mask = batch["observation"], batch["action_mask"]
    assert torch.equal(back.net(obs, mask), learner.net(obs, mask))


def test_without_room_branches_or_grid_it_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match="so does moves_first"):
        build_network(LearnerConfig(moves_first=True), ROOM.obs_dim, ROOM.nvec, None)
    with pytest.raises(ValueError, match="moves_first needs room.md's branches"):
        BranchingQNet(ROOM.obs_dim, (4, 4, 3, 3, 3, 2, 2, 2), (8,), cells=ROOM.cells, moves_first=True)
    plain = build_network(LearnerConfig(hidden=(8,), moves_first=True), ROOM.obs_dim, ROOM.nvec, ROOM.cells)
    assert plain.entered is None and plain.allocation is not None  # no table: the moves' one-hots alone


@pytest.mark.parametrize("observation", ["channel", "plan"])  # plan: its move values sit before the channel block
def test_with_the_channel_observation_the_allocation_reads_the_chosen_moves_features(observation: str) -> None:
    room = ROOM.replace(observation=observation)
    net = build_network(CFG, room.obs_dim, room.nvec, room.cells)
    assert net.move_features == 2 * M + 2
    assert build_network(CFG, ROOM.obs_dim, ROOM.nvec, ROOM.cells).move_features == 0  # base: none
    env = RoomEnv(room, batch_size=[8], seed=9)
    td = random_policy(room, seed=9)(env.reset())
    moves = _moves(td["action"])
    entered = env.neighbour_cells().gather(-1, moves.unsqueeze(-1)).squeeze(-1)  # (B, X)
    want = env._cell_features[entered.clamp(min=0)]
    torch.testing.assert_close(net.chosen_move_features(td["observation"], moves), want)
    values = net(td["observation"], td["action_mask"], td["action"])  # and the network runs on it
    assert values.shape == td["action_mask"].shape and torch.isfinite(values).all()


def test_phase_alignment_scores_each_phase_by_its_alignment_with_the_entered_cells(tmp_path: Path) -> None:
    room = ROOM.replace(observation="channel")
    cfg = LearnerConfig(hidden=(16,), moves_first=True, phase_alignment=True)
    net, obs, mask, action = _random_step(room, cfg, 11)
    # Everything else silent, robot 1's alignment alone counting: each sub-surface's greedy phase is the
    # codebook entry nearest robot 1's aligning phase at the cell it enters (cos(theta_j - phi) is largest).
    assert net.allocation is not None and net.alignment is not None
    with torch.no_grad():
        net.allocation[2].weight.zero_()
        net.allocation[2].bias.zero_()
        net.alignment.weight.zero_()
        net.alignment.bias.copy_(torch.tensor([1.0 if r == 1 else 0.0 for r in range(X) for _ in range(M)]))
    greedy = indices_from_one_hot(BranchArgmax(room.nvec)(net(obs, mask, action)), room.nvec)[:, :M]
    features = net.chosen_move_features(obs, _moves(action))[:, 1]  # [B, 2M + 2] of robot 1
    phi = torch.atan2(features[:, 2 + M :], features[:, 2 : 2 + M])
    nearest = torch.round(phi / (2 * torch.pi / room.n_phases)).long() % room.n_phases
    inside = (features[:, 2:] != 0).any(-1)  # a cell in an obstacle has no phase to align with
    assert inside.sum() > 16 and torch.equal(greedy[inside], nearest[inside])
    # the weights come from the allocation's hidden layer, and a checkpoint carries them
    learner = Learner(cfg, room.obs_dim, room.nvec, seed=3, cells=room.cells)
    batch = _batch(16, 2, room)
    before = learner.net.alignment.weight.clone()
    learner.update(batch)
    assert (learner.net.alignment.weight != before).any()
    back, _ = load_checkpoint(save_checkpoint(tmp_path / "ckpt", learner, room=room))
    assert torch.equal(back.net(obs, mask, action), learner.net(obs, mask, action))


def test_phase_alignment_without_the_channel_observation_or_moves_first_is_refused() -> None:
    with pytest.raises(ValueError, match="phase_alignment needs the channel observation"):
        build_network(
            LearnerConfig(hidden=(8,), moves_first=True, phase_alignment=True), ROOM.obs_dim, ROOM.nvec, ROOM.cells
        )
    with pytest.raises(ValueError, match="phase_alignment needs moves_first"):
        LearnerConfig(phase_alignment=True)


def test_move_values_rank_the_moves_as_the_plan_observation_does() -> None:
    room = ROOM.replace(observation="plan")
    cfg = LearnerConfig(hidden=(16,), moves_first=True, move_values=True)
    net = build_network(cfg, room.obs_dim, room.nvec, room.cells)
    env = RoomEnv(room, batch_size=[16], seed=4)
    td = env.reset()
    obs, mask = td["observation"], td["action_mask"]
    assert net.move_weights is not None
    # Everything else silent, the weights 1: each robot's greedy move is its best allowed move by the
    # plan's values (the planner's own ranking).
    with torch.no_grad():
        net.heads.weight.zero_()
        net.heads.bias.zero_()
        net.value.weight.zero_()
        net.move_weights.bias.fill_(1.0)
    greedy = _moves(BranchArgmax(room.nvec)(net(obs, mask)))
    values = env._move_values().view(16, X, 5)
    allowed = mask[:, env._move_slice].view(16, X, 5)
    best = values.masked_fill(~allowed, -torch.inf).argmax(-1)
    assert torch.equal(values.gather(-1, greedy.unsqueeze(-1)), values.gather(-1, best.unsqueeze(-1)))
    with pytest.raises(ValueError, match="move_values needs the plan observation"):
        build_network(cfg, ROOM.replace(observation="channel").obs_dim, room.nvec, room.cells)
    with pytest.raises(ValueError, match="move_values needs moves_first"):
        LearnerConfig(move_values=True)
    with pytest.raises(ValueError, match='learner.move_values needs room.observation = "plan"'):
        cfg.check_room("channel")


def test_an_allocations_q_advantage_is_its_predicted_step_rewards() -> None:
    # Phases and powers act on this step's rate alone: two actions that differ only in their allocation
    # differ in joint Q exactly as in the step reward the network predicts for them.
    torch.manual_seed(5)
    cfg = LearnerConfig(hidden=(16,), cell_embedding=4, moves_first=True, phase_alignment=False, allocation_reward=1.0)
    net = build_network(cfg, ROOM.obs_dim, ROOM.nvec, ROOM.cells)
    batch = _batch(32, 6)
    obs, action = batch["observation"], batch["action"]
    mask = torch.ones_like(batch["action_mask"])  # every choice allowed: no masked value in the sums
    values, reward = net.values_and_step_reward(obs, mask, action)
    assert torch.equal(values, net(obs, mask, action)) and reward.shape == (32,)
    other = action.clone()
    other[:, :LO] = other[:, :LO].reshape(32, M, ROOM.n_phases).roll(1, -1).flatten(1)  # other phases
    other[:, HI:] = other[:, HI:].reshape(32, X, -1).roll(1, -1).flatten(1)  # and powers, the same moves
    values_other, reward_other = net.values_and_step_reward(obs, mask, other)
    q, q_other = (values * action).sum(-1), (values_other * other).sum(-1)
    torch.testing.assert_close(q - q_other, reward - reward_other)
    assert (reward != reward_other).all()
    other[:, LO:HI] = other[:, LO:HI].reshape(32, X, 5).roll(1, -1).flatten(1)  # other moves: another baseline
    assert (net.values_and_step_reward(obs, mask, other)[1] != reward_other).all()
    with pytest.raises(ValueError, match="allocation_reward needs moves_first"):
        LearnerConfig(allocation_reward=1.0)
    with pytest.raises(ValueError, match="allocation_reward must be >= 0"):
        LearnerConfig(moves_first=True, allocation_reward=-1.0)
    with pytest.raises(RuntimeError, match="needs a network built with step_reward"):
        build_network(CFG, ROOM.obs_dim, ROOM.nvec, ROOM.cells).values_and_step_reward(obs, mask, action)


def _greedy_phase_share(allocation_reward: float) -> tuple[float, dict[str, float]]:
    """Train on batches whose step reward r_t pays 1 for phase 3 of sub-surface 0 alone, inside
    n-step returns drowned in noise 30 times that; the share of probe states whose greedy phase is 3."""
    torch.manual_seed(7)
    cfg = LearnerConfig(hidden=(32,), moves_first=True, allocation_reward=allocation_reward, lr=3e-3, gamma=0.5)
    learner = Learner(cfg, ROOM.obs_dim, ROOM.nvec, seed=0, cells=ROOM.cells)
    g = torch.Generator().manual_seed(8)
    for _ in range(100):
        batch = _batch(64, int(torch.randint(0, 10**6, (1,), generator=g)))
        batch["action_mask"][:] = True
        step = (indices_from_one_hot(batch["action"], ROOM.nvec)[:, 0] == 3).float().unsqueeze(-1)
        batch["next", "original_reward"] = step
        batch["next", "reward"] = step + 30.0 * torch.randn(64, 1, generator=g)
        metrics = learner.update(batch)
    probe = _batch(16, 99)
    probe["action_mask"][:] = True
    greedy = BranchArgmax(ROOM.nvec)(learner.net(probe["observation"], probe["action_mask"]))
    return float((indices_from_one_hot(greedy, ROOM.nvec)[:, 0] == 3).float().mean()), metrics


def test_the_step_reward_loss_finds_the_best_phase_where_the_returns_noise_hides_it() -> None:
    share, metrics = _greedy_phase_share(1.0)
    assert share >= 0.9 and metrics["reward_loss"] < 0.1
    share, metrics = _greedy_phase_share(0.0)  # the TD loss alone, on the same batches: not yet
    assert share <= 0.5 and "reward_loss" not in metrics


def test_strongest_alignment_aligns_the_phases_for_the_robot_entering_the_most_capacity() -> None:
    room = ROOM.replace(observation="plan")
    cfg = LearnerConfig(hidden=(16,), moves_first=True, phase_alignment=True, strongest_alignment=True)
    net, obs, mask, action = _random_step(room, cfg, 12)
    # Everything else silent, the strongest robot's term alone: each sub-surface's greedy phase is the
    # codebook entry nearest the aligning phase at the cell entered by the robot entering the most capacity.
    assert net.allocation is not None and net.alignment is not None and net.strongest is not None
    with torch.no_grad():
        net.allocation[2].weight.zero_()
        net.allocation[2].bias.zero_()
        net.alignment.weight.zero_()
        net.alignment.bias.zero_()
        net.strongest.weight.zero_()
        net.strongest.bias.fill_(1.0)
    greedy = indices_from_one_hot(BranchArgmax(room.nvec)(net(obs, mask, action)), room.nvec)[:, :M]
    features = net.chosen_move_features(obs, _moves(action))  # [B, X, 2M + 2]
    strongest = features[..., 0].argmax(-1)
    assert len(set(strongest.tolist())) > 1  # not always the same robot
    own = features[torch.arange(32), strongest]
    phi = torch.atan2(own[:, 2 + M :], own[:, 2 : 2 + M])
    nearest = torch.round(phi / (2 * torch.pi / room.n_phases)).long() % room.n_phases
    assert torch.equal(greedy, nearest)
    with pytest.raises(ValueError, match="strongest_alignment needs phase_alignment"):
        LearnerConfig(moves_first=True, strongest_alignment=True)


def test_strongest_power_gives_the_top_level_to_the_robot_entering_the_most_capacity() -> None:
    room = ROOM.replace(observation="channel")
    cfg = LearnerConfig(hidden=(16,), moves_first=True, strongest_power=True)
    net, obs, mask, action = _random_step(room, cfg, 13)
    mask = torch.ones_like(mask)
    # Everything else silent, the bonus on the top level alone: the strongest robot takes the top level,
    # the others the lowest of their tied levels.
    assert net.allocation is not None and net.power_bonus is not None
    with torch.no_grad():
        net.allocation[2].weight.zero_()
        net.allocation[2].bias.zero_()
        net.power_bonus.weight.zero_()
        net.power_bonus.bias.copy_(torch.tensor([0.0] * (room.power_levels - 1) + [1.0]))
    levels = indices_from_one_hot(BranchArgmax(room.nvec)(net(obs, mask, action)), room.nvec)[:, M + X :]
    strongest = net.chosen_move_features(obs, _moves(action))[..., 0].argmax(-1)
    assert len(set(strongest.tolist())) > 1
    expected = torch.zeros(32, X, dtype=torch.long)
    expected[torch.arange(32), strongest] = room.power_levels - 1
    assert torch.equal(levels, expected)
    with pytest.raises(ValueError, match="strongest_power needs the channel observation"):
        build_network(cfg, ROOM.obs_dim, ROOM.nvec, ROOM.cells)
    with pytest.raises(ValueError, match="strongest_power needs moves_first"):
        LearnerConfig(strongest_power=True)
    with pytest.raises(ValueError, match='learner.strongest_power needs room.observation = "channel" or "plan"'):
        cfg.check_room("base")


def _around_one_cell(cfg: LearnerConfig, values: list[list[float]]) -> tuple[BranchingQNet, torch.Tensor]:
    """A network of `cfg` whose move values are `values` (robot by robot: right, left, stay, up,
    down) in every state, and an observation with robots 0-2 at cells (5, 5), (6, 6), (7, 5): robot
    0's right, robot 1's down and robot 2's left all enter cell (6, 5)."""
    net = build_network(cfg, ROOM.obs_dim, ROOM.nvec, ROOM.cells)
    _, nx, ny = ROOM.cells
    obs = torch.zeros(1, ROOM.obs_dim)
    for r, (i, j) in enumerate([(5, 5), (6, 6), (7, 5)]):
        obs[0, 2 * r], obs[0, 2 * r + 1] = (i + 0.5) / nx, (j + 0.5) / ny
    with torch.no_grad():
        net.heads.weight.zero_()
        net.heads.bias.copy_(torch.tensor(values).flatten())
    return net, obs


def test_resolved_moves_send_no_two_robots_into_one_cell_robots_in_index_order() -> None:
    cfg = LearnerConfig(hidden=(16,), moves_first=True, resolve_moves=True)
    mask = torch.ones(1, sum(ROOM.nvec))
    # Each robot's best move on its own enters (6, 5): robot 0 takes it, robots 1 and 2 their next best.
    clash = [[3.0, 0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.5, 0.0, 2.0], [0.0, 1.0, 0.9, 0.0, 0.0]]
    net, obs = _around_one_cell(cfg, clash)
    greedy = BranchArgmax(ROOM.nvec)(net.greedy_values(obs, mask))
    assert _moves(greedy).tolist() == [[0, 2, 2]]
    acted = make_q_policy(net)(TensorDict(observation=obs, action_mask=mask.bool()))
    assert _moves(acted["action"]).tolist() == [[0, 2, 2]]
    values = net(obs, mask)
    assert torch.equal(acted["action_value"], values)  # what the actors' priorities read: every move's own
    assert torch.equal(net(obs, mask, greedy), values)  # the allocation at those moves
    assert (values[:, LO:HI] > -1e8).all()  # and every move valued as it is (an explored one too):
    explored = greedy.clone()  # robot 1 re-drawn to "up", as the actors' per-branch exploration may
    explored[0, LO + 5 : LO + 10] = torch.tensor([0, 0, 0, 1, 0])
    priority = initial_priorities(values, explored, torch.zeros(1), torch.zeros(1), values, ROOM.nvec, 0.9)
    assert priority.item() < 100.0  # (with the explored move's entry masked it read about 1e9)
    plain = build_network(LearnerConfig(hidden=(16,), moves_first=True), ROOM.obs_dim, ROOM.nvec, ROOM.cells)
    plain.load_state_dict(net.state_dict())
    assert _moves(BranchArgmax(ROOM.nvec)(plain(obs, mask))).tolist() == [[0, 4, 1]]  # the switch off: the clash
    # Robot 0 stays: robot 1 enters (6, 5) before robot 2, whose value for it is the higher one.
    net, obs = _around_one_cell(cfg, [[0.0, 0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.5, 0.0, 2.0], [0.0, 5.0, 0.9, 0.0, 0.0]])
    assert _moves(BranchArgmax(ROOM.nvec)(net.greedy_values(obs, mask))).tolist() == [[2, 4, 2]]
    # The masks still rule: robot 0's right masked, robot 1 takes its down.
    net, obs = _around_one_cell(cfg, clash)
    mask[0, LO + 0] = 0
    assert _moves(BranchArgmax(ROOM.nvec)(net.greedy_values(obs, mask))).tolist() == [[2, 4, 2]]
    with pytest.raises(ValueError, match="resolve_moves needs moves_first"):
        LearnerConfig(resolve_moves=True)


def test_with_resolved_moves_the_env_refuses_no_greedy_move_for_another_robots_cell() -> None:
    refused = {}
    for resolve in (False, True):
        torch.manual_seed(7)
        net = build_network(
            LearnerConfig(hidden=(16,), moves_first=True, resolve_moves=resolve), ROOM.obs_dim, ROOM.nvec, ROOM.cells
        )
        env = RoomEnv(ROOM, batch_size=[64], seed=3)
        td, refused[resolve] = env.reset(), 0
        for _ in range(40):
            td = make_q_policy(net)(td)
            all_stay = (_moves(td["action"]) == 2).all(-1)  # a refused step, not a refused move
            td = env.step(td)["next"]
            refused[resolve] += int((td["refused"].squeeze(-1) - all_stay.long()).sum())
    assert refused[False] > 0 and refused[True] == 0


def test_with_resolved_moves_the_target_bootstraps_at_the_resolved_moves() -> None:
    cfg = LearnerConfig(hidden=(16,), moves_first=True, resolve_moves=True)
    learner = Learner(cfg, ROOM.obs_dim, ROOM.nvec, seed=1, cells=ROOM.cells)
    clash = [[3.0, 0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.5, 0.0, 2.0], [0.0, 1.0, 0.9, 0.0, 0.0]]
    _, obs = _around_one_cell(cfg, clash)  # every next state: three robots around cell (6, 5)
    batch = _batch(4, 5)
    batch["next", "observation"] = obs.expand(4, -1).clone()
    batch["next", "action_mask"] = torch.ones_like(batch["next", "action_mask"])
    with torch.no_grad():  # the online network's moves clash as `_around_one_cell`'s do
        learner.net.heads.weight.zero_()
        learner.net.heads.bias.copy_(torch.tensor(clash).flatten())
    _, target = learner.chosen_and_target(batch)
    nxt = batch["next"]
    best = BranchArgmax(ROOM.nvec)(learner.net.greedy_values(nxt["observation"], nxt["action_mask"]))
    assert _moves(best).tolist() == [[0, 2, 2]] * 4  # the resolved moves, not each robot's own best
    v = (learner._target_net(nxt["observation"], nxt["action_mask"], best) * best).sum(-1)
    not_term = 1.0 - nxt["terminated"].float().squeeze(-1)
    torch.testing.assert_close(target, nxt["reward"].squeeze(-1) + cfg.gamma * not_term * v)
