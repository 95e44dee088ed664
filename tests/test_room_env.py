"""The batched env: specs, masks as properties over many rooms, resets, schemes, configuration."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from risnoma.actors.room import RoomEnv, endpoint_sets, run_episodes
from risnoma.actors.room.geometry import STAY, UNREACHABLE, Geometry, _wavefront
from risnoma.actors.room.model import best_single_capacity
from risnoma.actors.room.policies import (
    RandomPolicy,
    RateAwarePolicy,
    greedy_policy,
    masked_uniform,
    one_hot_action,
    shortest_policy,
)
from risnoma.policy.actions import indices_from_one_hot
from risnoma.policy.room_config import ConfigError, RoomConfig


def _random_rollout(config: RoomConfig, b: int, seed: int):
    """Masked random actions until every room has finished once; per-room arrival and checks."""
    env = RoomEnv(config, batch_size=[b], seed=seed)
    gen = torch.Generator().manual_seed(seed)
    td = env.reset()
    finished = torch.zeros(b, dtype=torch.bool)
    arrived = torch.zeros(b, dtype=torch.bool)
    free = torch.as_tensor(env.geometry.free.reshape(-1))
    while not finished.all():
        mask = td["action_mask"]
        choice = masked_uniform(mask, config.nvec, gen)
        td["action"] = one_hot_action(choice, config.nvec)
        out = env.step(td)["next"]
        live = ~finished
        pos = env.pos[live]
        assert free[pos].all(), "a robot entered an obstacle"
        assert (pos[:, :, None] != pos[:, None, :]).sum((1, 2)).eq(pos.shape[1] * (pos.shape[1] - 1)).all(), (
            "two robots share a cell"
        )
        done = out["done"].squeeze(1)
        arrived |= done & out["terminated"].squeeze(1) & live
        assert (env.t[live] <= env.horizon[live]).all()
        finished |= done
        td = out
    return arrived


def test_check_env_specs():
    check_env_specs(RoomEnv(RoomConfig(), batch_size=[4], seed=0))
    check_env_specs(RoomEnv(RoomConfig(elements=30, scheme="RIS-NOMA-2bit"), batch_size=[2], seed=1))


def test_shapes_follow_the_config():
    env = RoomEnv(RoomConfig(), batch_size=[3])
    td = env.reset()
    assert td["observation"].shape == (3, 23)
    assert td["action_mask"].shape == (3, 4 * 8 + 3 * 5 + 3 * 4)
    assert env.action_spec.shape == (3, 59)
    assert RoomConfig(elements=30).obs_dim == 25


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_single_robot_always_arrives(seed):
    # Without other robots the reachability mask alone decides: arrival holds by construction.
    assert _random_rollout(RoomConfig(robots=1), 128, seed).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_masked_random_three_robots(seed):
    arrived = _random_rollout(RoomConfig(), 256, seed)
    # Obstacles and shared cells are excluded in every step (asserted inside). Arrival is all but
    # guaranteed: two robots boxed in against each other can still run out of time (see env.py).
    assert arrived.float().mean() >= 0.95


def test_partial_reset_only_resets_finished_rooms():
    config = RoomConfig()
    env = RoomEnv(config, batch_size=[8], seed=0)
    td = env.reset()
    td["action"] = env.action_spec.rand()
    td = env.step(td)
    t_before = env.t.clone()
    reset = torch.zeros(8, 1, dtype=torch.bool)
    reset[2] = True
    out = env.reset(td.set("_reset", reset).select("_reset"))
    assert env.t[2] == 0 and (env.t[torch.arange(8) != 2] == t_before[torch.arange(8) != 2]).all()
    assert torch.equal(out["observation"][2], env._observation()[2])


def test_auto_reset_observations_match_the_state():
    # Through step_and_maybe_reset (what collectors and actors use), every room's observation and
    # mask, reset or not, are those of its current state.
    config = RoomConfig()
    env = RoomEnv(config, batch_size=[16], seed=3)
    policy = RandomPolicy(config, 3)
    td = env.reset()
    resets = 0
    for _ in range(300):
        out, td = env.step_and_maybe_reset(policy(td))
        resets += int(out["next", "done"].sum())
        assert torch.equal(td["observation"], env._observation()) and torch.equal(td["action_mask"], env._mask())
    assert resets > 0


@pytest.mark.parametrize("observation", ["routing", "channel", "plan"])
def test_extended_observations_match_the_state_and_the_specs(observation):
    config = RoomConfig(observation=observation)
    env = RoomEnv(config, batch_size=[8], seed=5)
    check_env_specs(env)
    td = env.reset()
    policy = RandomPolicy(config, 5)
    for _ in range(40):
        out, td = env.step_and_maybe_reset(policy(td))
        obs = td["observation"]
        assert obs.shape == (8, config.obs_dim) and torch.isfinite(obs).all()
        assert torch.equal(obs, env._observation())
    base = 6 * config.robots + config.n_sub + 1
    # routing: slack (steps left - geodesic distance to the goal) / 50 per robot, then steps left / 100
    left = (env.horizon - env.t).float()
    slack = (left[:, None] - env.distance_to_goal().float()) / 50.0
    assert torch.allclose(obs[:, base : base + config.robots], slack)
    assert torch.allclose(obs[:, base + config.robots], left / 100.0)
    assert RoomConfig(observation=observation).obs_dim == base + config.robots + 1 + (
        5 * config.robots * (2 * config.n_sub + 2) if observation in ("channel", "plan") else 0
    ) + (5 * config.robots if observation == "plan" else 0)


@functools.lru_cache(maxsize=24)  # the tables of the rooms in play (4 rooms x 3 robots), not every episode's
def _reference_values(env: RoomEnv, goal: int, steps: int) -> torch.Tensor:
    """The rate-aware planner's programme written out on the neighbour table, by time (not the env's
    or the planner's `rate_to_go`): V[t, c], the most rate a robot at c after t steps can still
    collect and be at `goal` after `steps` steps (-inf where it cannot)."""
    nb = torch.as_tensor(env.geometry.neighbours)
    valid = (nb >= 0) & torch.as_tensor(env.geometry.free.reshape(-1))[nb.clamp(min=0)]
    nxt = nb.clamp(min=0)  # (n_cells, 5)
    capacity = torch.as_tensor(best_single_capacity(env.config), dtype=torch.float32)
    values = torch.full((steps + 1, len(capacity)), -torch.inf)
    values[steps, goal] = 0.0
    gain = torch.where(valid, capacity[nxt], torch.tensor(-torch.inf))
    for t in range(steps - 1, -1, -1):
        values[t] = (gain + values[t + 1][nxt]).masked_fill(~valid, -torch.inf).max(1).values
    return values


def _planner_move_scores(env: RoomEnv) -> torch.Tensor:
    """The rate-aware planner's score of every robot's 5 moves (B, X, 5) from the reference programme:
    the entered cell's capacity plus its value there a step later, on the planner's deadline N less
    `reserve_steps` (-inf off the room, which the planner's mask removes)."""
    capacity = torch.as_tensor(best_single_capacity(env.config), dtype=torch.float32)
    targets = env.neighbour_cells()
    score = torch.full(targets.shape, -torch.inf)
    for r in range(targets.shape[0]):
        steps = max(int(env.horizon[r]) - env.config.reserve_steps, 1)
        for i in range(targets.shape[1]):
            plan = _reference_values(env, int(env.goal[r, i]), steps)
            row = plan[min(int(env.t[r]) + 1, plan.shape[0] - 1)]
            inside = targets[r, i] >= 0
            cells = targets[r, i].clamp(min=0)
            score[r, i] = torch.where(inside, capacity[cells] + row[cells], torch.tensor(-torch.inf))
    return score


def test_plan_observation_is_the_rate_aware_planners_move_scores():
    # Each move's entry: (its score - the best move's) / 10, floored at -1, where the score is what the
    # rate-aware planner ranks moves by; checked along the planner's own rollouts, across resets.
    config = RoomConfig(observation="plan")
    env = RoomEnv(config, batch_size=[4], seed=3)
    planner = RateAwarePolicy(config).bind(env)
    td = env.reset()
    start = 6 * config.robots + config.n_sub + 1 + config.robots + 1
    resets = 0
    for _ in range(140):
        score = _planner_move_scores(env)
        best = score.max(-1, keepdim=True).values
        expected = torch.where(torch.isfinite(best), ((score - best) / 10).clamp(min=-1), torch.tensor(-1.0))
        block = td["observation"][:, start : start + 5 * config.robots].view(4, config.robots, 5)
        assert torch.allclose(block, expected, atol=1e-4)
        assert (block.max(-1).values == 0)[torch.isfinite(best.squeeze(-1))].all()  # the best move: 0
        out, td = env.step_and_maybe_reset(planner(td))
        resets += int(out["next", "done"].sum())
    assert resets >= 2  # the tables of rooms reset mid-run are checked too


def test_the_planner_reading_the_envs_tables_acts_as_with_its_own():
    # With the plan observation the rate-aware planner ranks moves by the env's tables (the demonstration
    # rooms' env has them anyway); the same rooms under the channel observation: the same actions.
    runs = []
    for observation in ("channel", "plan"):
        config = RoomConfig(observation=observation)
        env = RoomEnv(config, batch_size=[3], seed=8)
        planner = RateAwarePolicy(config, quick=True).bind(env)
        td, actions, resets = env.reset(), [], 0
        for _ in range(130):
            out, td = env.step_and_maybe_reset(planner(td))
            actions.append(out["action"])
            resets += int(out["next", "done"].sum())
        runs.append(torch.stack(actions))
        assert resets >= 1  # and on the tables of a room reset mid-run
    assert torch.equal(runs[0], runs[1])
    with pytest.raises(ValueError, match='move_scores needs room.observation = "plan"'):
        RoomEnv(RoomConfig(), batch_size=[1]).move_scores()


def test_the_strongest_allocation_aligns_for_the_robot_entering_the_most_capacity():
    # `allocation = "strongest"`: every sub-surface at the codebook phase nearest the one that aligns
    # its cascade with the direct path of the robot whose cell has the most single-robot capacity, and
    # the powers the best for those phases; the planner's moves stay the search's.
    config = RoomConfig(observation="plan")
    capacity = torch.as_tensor(best_single_capacity(config))
    runs = {}
    for allocation in ("search", "strongest"):
        env = RoomEnv(config, batch_size=[4], seed=9)
        planner = RateAwarePolicy(config, quick=True, allocation=allocation).bind(env)
        td, steps = env.reset(), []
        for _ in range(12):
            out, td = env.step_and_maybe_reset(planner(td))
            steps.append((env.pos.clone(), out["action"]))
        runs[allocation] = steps
    m, x, book = config.n_sub, config.robots, 2 * np.pi / config.n_phases
    model = env.model
    for (cells, action), (same_cells, _) in zip(runs["strongest"], runs["search"], strict=True):
        assert torch.equal(cells, same_cells)  # the same moves
        chosen = indices_from_one_hot(action, config.nvec)
        first = cells.gather(1, capacity[cells].argmax(1, keepdim=True)).squeeze(1)
        align = model.direct[first].angle().unsqueeze(1) - model.cascade[first].angle()
        assert torch.equal(chosen[:, :m], torch.remainder(torch.round(align / book), config.n_phases).long())
        levels = chosen[:, m + x :]
        rate = model.evaluate(cells, chosen[:, :m], levels, config.order)[1].sum(-1)
        for other in itertools.product(range(config.power_levels), repeat=x):  # no levels do better
            tried = torch.tensor(other).expand_as(levels)
            assert (model.evaluate(cells, chosen[:, :m], tried, config.order)[1].sum(-1) <= rate + 1e-9).all()
    with pytest.raises(ValueError, match="allocation must be one of 'search', 'strongest'; got 'best'"):
        RateAwarePolicy(config, allocation="best")
    # Under OMA every robot's rate counts: the rule is not the demonstrator's there, the search is.
    oma = RoomConfig(scheme="RIS-OMA", observation="plan")
    actions = {}
    for allocation in ("search", "strongest"):
        env = RoomEnv(oma, batch_size=[4], seed=9)
        planner = RateAwarePolicy(oma, quick=True, allocation=allocation).bind(env)
        td, actions[allocation] = env.reset(), []
        for _ in range(6):
            out, td = env.step_and_maybe_reset(planner(td))
            actions[allocation].append(out["action"])
    assert all(torch.equal(a, b) for a, b in zip(actions["search"], actions["strongest"], strict=True))


def test_plan_tables_survive_other_rooms_resets_and_longer_horizons():
    config = RoomConfig(observation="plan")
    env = RoomEnv(config, batch_size=[3], seed=1)
    env.reset()
    steps = env._steps(slice(None))
    short = int(steps.argmin())
    before = env._observation()
    kept = env._togo[short, :, : int(steps[short]) + 1].clone()
    # reset every other room with far endpoints (a longer horizon than any before: the table grows)
    far = [[1.05, 5.95, 6.85, 0.15], [6.95, 5.95, 1.15, 0.15], [4.05, 5.05, 4.05, 0.95]]
    env.set_endpoints(torch.tensor([far]))
    which = torch.ones(3, dtype=torch.bool)
    which[short] = False
    env._reset(TensorDict(_reset=which.unsqueeze(1), batch_size=[3]))
    assert env._togo.shape[2] > int(steps.max()) + 1
    assert torch.equal(env._togo[short, :, : int(steps[short]) + 1], kept)
    assert torch.equal(env._observation()[short], before[short])
    # and the rooms just reset score their moves as the planner's own tables do
    score = _planner_move_scores(env)
    torch.testing.assert_close(env.move_scores()[which], score[which])


def test_channel_features_give_each_sub_surface_its_aligning_phase():
    # For a robot alone at a cell, the codebook phase nearest the feature's angle is the one that
    # adds that sub-surface's cascade most coherently to the direct path.
    config = RoomConfig(observation="channel")
    env = RoomEnv(config, batch_size=[1], seed=0)
    model, table = env.model, env._cell_features
    free = torch.nonzero(torch.as_tensor(env.geometry.free.reshape(-1))).squeeze(1)
    for cell in free[:: len(free) // 25].tolist():
        cos, sin = table[cell, 2 : 2 + config.n_sub], table[cell, 2 + config.n_sub :]
        angle = torch.atan2(sin, cos).double()
        for m in range(config.n_sub):
            phasors = model.phasors  # e^{j 2 pi n / 2^B0}
            total = (model.cascade[cell, m] * phasors + model.direct[cell]).abs()
            nearest = torch.remainder(torch.round(angle[m] / (2 * np.pi / config.n_phases)), config.n_phases).long()
            assert total[nearest] >= total.max() - 1e-12 * total.max()
        assert 0.0 <= table[cell, 1] <= 1.0 and table[cell, 0] >= 0.0
    # a move out of the room or into an obstacle sees zeros
    env.pos[:] = torch.as_tensor(
        [env.geometry.cell_of(0.05, 5.45), env.geometry.cell_of(4.05, 5.45), env.geometry.cell_of(6.95, 5.45)]
    )
    feats = env._observation()[0, 6 * config.robots + config.n_sub + 1 + config.robots + 1 :].view(config.robots, 5, -1)
    outside = env.neighbour_cells()[0] < 0
    assert outside.any() and (feats[outside] == 0).all() and (feats[~outside] != 0).any()


@pytest.mark.parametrize("share", [0.0, 0.5, 1.0])
def test_uniform_share_mixes_candidate_and_uniform_endpoints(share):
    config = RoomConfig()
    env = RoomEnv(config, batch_size=[400], seed=2)
    sets = env.draw_endpoint_sets(3)
    env.set_endpoints(sets)
    env.uniform_share = share
    env.reset()
    cells = torch.stack([env.start, env.goal], -1)  # (B, X, 2)
    from_sets = (cells[:, None] == env._candidates[None]).all(-1).all(-1).any(1)  # (B,)
    uniform = float((~from_sets).float().mean())
    assert abs(uniform - share) < 0.08
    assert env._separated(env.start).all() and env._separated(env.goal).all()


def test_seeded_and_reproducible():
    config = RoomConfig()

    def run(seed: int) -> torch.Tensor:
        env = RoomEnv(config, batch_size=[4], seed=seed)
        env.set_seed(seed)
        policy = RandomPolicy(config, seed)
        return env.rollout(20, policy, break_when_any_done=False)["next", "reward"]

    assert torch.equal(run(5), run(5))
    assert not torch.equal(run(5), run(6))


def test_fixed_phase_scheme_ignores_phase_branches():
    config = RoomConfig(
        scheme="RIS-Fix-NOMA", endpoints=((1.05, 5.45, 2.05, 0.55), (4.05, 5.45, 4.05, 0.55), (6.95, 5.45, 6.05, 0.55))
    )
    rewards = []
    for phase in (0, 5):
        env = RoomEnv(config, batch_size=[1], seed=0)
        td = env.reset()
        choice = torch.tensor([[phase] * config.n_sub + [4, 4, 4] + [1, 2, 3]])
        td["action"] = one_hot_action(choice, config.nvec)
        rewards.append(env.step(td)["next", "reward"])
    assert torch.equal(rewards[0], rewards[1])


def test_all_stay_step_is_refused():
    env = RoomEnv(RoomConfig(), batch_size=[2], seed=0)
    td = env.reset()
    c = env.config
    choice = torch.tensor([[0] * c.n_sub + [2] * c.robots + [0] * c.robots] * 2)  # every robot stays
    td["action"] = one_hot_action(choice, c.nvec)
    out = env.step(td)["next"]
    assert (out["refused"] == 1).all()


def test_conflicting_moves_are_refused_not_shared():
    # Two robots two cells apart both step into the cell between them: one goes, one is refused.
    config = RoomConfig(endpoints=((3.05, 5.45, 2.05, 0.55), (3.25, 5.45, 4.05, 0.55), (6.05, 5.45, 6.05, 0.55)))
    env = RoomEnv(config, batch_size=[1], seed=0)
    td = env.reset()
    choice = torch.tensor([[0] * config.n_sub + [0, 1, 4] + [0, 0, 0]])  # right, left, down
    td["action"] = one_hot_action(choice, config.nvec)
    out = env.step(td)["next"]
    assert int(out["refused"]) == 1
    assert len(set(env.pos[0].tolist())) == 3
    assert float(out["reward"]) < float(out["sum_rate"]) - 9.0


def test_evaluation_reports_arrival_and_path():
    config = RoomConfig()
    sets = endpoint_sets(config, 3, seed=4)
    reports = run_episodes(config, shortest_policy(config), sets)
    for r in reports:
        assert r.arrived and r.steps <= r.horizon and r.refused == 0
        assert len(r.positions) == r.steps + 1 and len(r.path_length) == 3
        assert r.sum_rate == pytest.approx(sum(sum(step) for step in r.rates), rel=1e-5)


@pytest.mark.parametrize(
    ("field", "change"),
    [
        ("elements", dict(elements=22)),
        ("room_x", dict(room_x=-1.0)),
        ("robots", dict(robots=0)),
        ("endpoints", dict(endpoints=((1.05, 2.45, 2.05, 0.55),) * 3)),
        ("scheme", dict(scheme="RIS-QUANTUM")),
        ("observation", dict(observation="everything")),
        ("make_way", dict(make_way="yes")),
        ("late_heads_home", dict(late_heads_home=1)),
    ],
)
def test_bad_configuration_names_the_field(field, change):
    with pytest.raises(ConfigError, match=field):
        RoomConfig(**change)


def test_toml_round_trip_and_unknown_key(tmp_path):
    path = tmp_path / "room.toml"
    path.write_text("[room]\nelements = 30\nscheme = 'RIS-OMA'\n")
    config = RoomConfig.from_toml(path)
    assert config.n_sub == 6 and config.access == "oma"
    path.write_text("[room]\nelemnts = 30\n")
    with pytest.raises(ConfigError, match="elemnts"):
        RoomConfig.from_toml(path)


def test_endpoint_sets_respect_bands_and_separation():
    config = RoomConfig()
    sets = endpoint_sets(config, 64, seed=9)
    env = RoomEnv(config, batch_size=[64])
    env.assign_endpoints(sets)  # raises if a goal is outside the band or a cell is not free
    cells = np.array([[[int(v / config.cell) for v in row] for row in s] for s in sets])
    for s in cells:
        for a in range(3):
            for b in range(a + 1, 3):
                assert max(abs(s[a, 0] - s[b, 0]), abs(s[a, 1] - s[b, 1])) >= 2
                assert max(abs(s[a, 2] - s[b, 2]), abs(s[a, 3] - s[b, 3])) >= 2


GOOD = [[1.05, 5.45, 2.05, 0.55], [4.05, 5.45, 4.05, 0.55], [6.05, 5.45, 6.05, 0.55]]


def _with(robot: int, row: list[float]) -> list[list[float]]:
    out = [list(r) for r in GOOD]
    out[robot] = row
    return out


@pytest.mark.parametrize(
    ("robot", "row", "message"),
    [
        (1, [1.05, 5.45, 4.05, 0.55], "the starts of robots 0 and 1 are 0 cell(s) apart"),  # same start cell
        (1, [1.15, 5.45, 4.05, 0.55], "the starts of robots 0 and 1 are 1 cell(s) apart"),  # neighbours
        (2, [6.05, 5.45, 4.15, 0.65], "the goals of robots 1 and 2 are 1 cell(s) apart"),
        (1, [4.05, 4.95, 4.05, 0.55], "robot 1: start (4.05, 4.95) is not in the start band"),
        (2, [6.05, 4.45, 6.05, 0.55], "robot 2: start position (6.05, 4.45) is inside an obstacle"),
        (0, [1.05, 5.45, 1.05, 0.55], "robot 0: goal (1.05, 0.55) is not in the goal band"),
        (2, [6.05, 5.45, 6.05, 1.05], "robot 2: goal (6.05, 1.05) is not in the goal band"),
        (2, [6.05, 5.45, 6.05, 1.55], "robot 2: goal position (6.05, 1.55) is inside an obstacle"),
        (0, [8.5, 5.45, 2.05, 0.55], "robot 0: start position (8.5, 5.45) is outside the room"),
    ],
)
def test_set_endpoints_rejects_bad_sets(robot, row, message):
    env = RoomEnv(RoomConfig(), batch_size=[2])
    with pytest.raises(ValueError, match="^endpoint set 1") as info:
        env.assign_endpoints([GOOD, _with(robot, row)])
    assert message in str(info.value)
    assert env._assigned is None and env._candidates is None  # nothing half-taken
    env.assign_endpoints([GOOD, GOOD])  # the good set alone passes


def test_greedy_falls_back_to_an_allowed_move_when_only_all_stay_is_left():
    config = RoomConfig()
    env = RoomEnv(config, batch_size=[2])
    env.assign_endpoints([GOOD, GOOD])
    policy = greedy_policy(config).bind(env)
    td = env.reset()
    n_phase = config.n_sub * config.n_phases
    moves = td["action_mask"][:, n_phase : n_phase + 5 * config.robots].view(2, config.robots, 5)
    moves[0] = False
    moves[0, :, STAY] = True  # room 0: every robot may only stay (the all-stay step is then the only one)
    td["action_mask"][:, n_phase : n_phase + 5 * config.robots] = moves.flatten(1)
    action = policy(td)["action"]
    assert (action.bool() & ~td["action_mask"]).sum() == 0, "greedy took a masked choice"
    chosen = action[:, n_phase : n_phase + 5 * config.robots].view(2, config.robots, 5).argmax(-1)
    assert chosen[0].eq(STAY).all()
    assert not chosen[1].eq(STAY).all()  # room 1 is unconstrained: greedy still moves


def _tensors(obj: object) -> dict[str, torch.Tensor]:
    return {k: v for k, v in vars(obj).items() if isinstance(v, torch.Tensor)}


@pytest.mark.parametrize("fading", ["mean", "sampled"])
def test_an_explicit_device_steps_like_the_default_and_keeps_everything_on_it(fading):
    """`RoomEnv(device=...)` (an actor's `device`): the same trajectories as the default, and every
    table and state tensor of the env and its model on that device (on CUDA the same code runs)."""
    config = RoomConfig(fading=fading)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    a, b = RoomEnv(config, batch_size=[6], seed=4), RoomEnv(config, batch_size=[6], seed=4, device=device)
    assert b.device == device and b.model.device == device
    ga = torch.Generator().manual_seed(1)  # one draw of actions for both: b gets a's, moved
    ta, tb = a.reset(), b.reset()
    for _ in range(25):
        ta["action"] = one_hot_action(masked_uniform(ta["action_mask"], config.nvec, ga), config.nvec)
        tb["action"] = ta["action"].to(device)
        oa, ta = a.step_and_maybe_reset(ta)
        ob, tb = b.step_and_maybe_reset(tb)
        if device.type == "cpu":
            assert torch.equal(oa["next", "observation"], ob["next", "observation"])
            assert torch.equal(oa["next", "reward"], ob["next", "reward"])
        assert all(v.device == device for v in ob.values(include_nested=True, leaves_only=True))
    for name, tensor in {**_tensors(b), **_tensors(b.model)}.items():
        assert tensor.device == device, name
    with pytest.raises(ValueError, match="the room model is on"):
        RoomEnv(config, model=b.model, device="meta")


def _bfs(free: np.ndarray, goal: int) -> np.ndarray:
    """Distances from `goal` over free cells, 4 neighbours, searched cell by cell (the oracle)."""
    from collections import deque

    nx, ny = free.shape
    dist = np.full(nx * ny, UNREACHABLE, dtype=np.int64)
    dist[goal] = 0
    queue = deque([goal])
    while queue:
        c = queue.popleft()
        x, y = divmod(c, ny)
        for tx, ty in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if 0 <= tx < nx and 0 <= ty < ny and free[tx, ty] and dist[tx * ny + ty] == UNREACHABLE:
                dist[tx * ny + ty] = dist[c] + 1
                queue.append(tx * ny + ty)
    return dist


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 9), st.integers(1, 9), st.data())
def test_geodesic_maps_on_any_grid(nx, ny, data):
    """Walls that cut the grid in parts, single cells, rows of one: the maps are the plain BFS's
    (UNREACHABLE behind walls and in obstacle cells)."""
    cells = data.draw(st.lists(st.booleans(), min_size=nx * ny, max_size=nx * ny))
    free = np.array(cells, dtype=bool).reshape(nx, ny)
    free.flat[data.draw(st.integers(0, nx * ny - 1))] = True
    goals = np.flatnonzero(free)
    maps = _wavefront(free, goals)
    assert maps.shape == (len(goals), nx * ny) and maps.dtype == np.int64
    for row, goal in zip(maps, goals, strict=True):
        np.testing.assert_array_equal(row, _bfs(free, int(goal)))


def test_default_room_geodesics_match_the_per_goal_search():
    geo = Geometry(RoomConfig())
    maps = geo.all_geodesics()
    assert maps.shape == (len(geo.goal_cells), geo.n_cells)
    for k in range(0, len(geo.goal_cells), 29):
        goal = int(geo.goal_cells[k])
        np.testing.assert_array_equal(maps[k], _bfs(geo.free, goal))
        np.testing.assert_array_equal(geo.geodesic(goal), maps[k])
    assert (maps[:, ~geo.free.reshape(-1)] == UNREACHABLE).all()


# A room where the per-robot masks alone let two robots park across a third's only way out: uniform
# endpoint set 15 of bench/learning_quality.py's 20 (robot 0 from (1.05, 5.15) to (6.15, 0.05)).
CORNER_SET = [[1.05, 5.15, 6.15, 0.05], [1.15, 5.45, 4.55, 0.55], [1.25, 5.25, 4.85, 0.15]]


def _placed(config: RoomConfig, sets, cells, t: int) -> RoomEnv:
    """A room of `sets` whose robots stand on `cells` ((x, y) each, m) at step t."""
    env = RoomEnv(config, batch_size=[1], seed=0)
    env.assign_endpoints(np.asarray([sets]))
    env.reset()
    env.pos[0] = torch.tensor([env.geometry.cell_of(x, y) for x, y in cells])
    env.t[0] = t
    return env


def _moves(env: RoomEnv) -> torch.Tensor:
    """The move masks (X, 5) of room 0 (right, left, stay, up, down)."""
    return env._mask()[0, env._move_slice].view(env.config.robots, 5)


@pytest.mark.parametrize("make_way", [True, False])
def test_a_robot_out_of_slack_makes_the_holder_of_its_way_move_off(make_way):
    # Robot 0 in the corner (0.15, 0.05), its goal 60 cells east, 2 steps of slack left (its
    # reserve): its only way closer, (0.25, 0.05), is robot 2's cell; robot 1 holds (0.15, 0.15).
    config = RoomConfig(make_way=make_way)
    env = _placed(config, CORNER_SET, [(0.15, 0.05), (0.15, 0.15), (0.25, 0.05)], t=128 - 60 - 2)
    assert int(env.horizon[0]) == 128 and int(env.distance_to_goal()[0, 0]) == 60
    moves = _moves(env)
    assert moves[0].tolist() == [False, False, True, False, False]  # robot 0 can only wait
    if make_way:
        # robot 2 must leave robot 0's way: no stay; east or up, both still on time for it
        assert not moves[2, STAY] and moves[2].any()
    else:
        assert moves[2, STAY]
    assert moves[1, STAY]  # robot 1 holds no cell robot 0 needs: its masks are its own


@pytest.mark.parametrize("slack", [3, 0, -4])
def test_a_robot_with_slack_to_spare_or_none_left_is_not_made_way_for(slack):
    # 3: robot 0 may still wait a step without spending its reserve; 0 or less: waiting for the
    # holder to leave would make it late anyway, so the holder keeps its own masks
    env = _placed(RoomConfig(), CORNER_SET, [(0.15, 0.05), (0.15, 0.15), (0.25, 0.05)], t=128 - 60 - slack)
    assert _moves(env)[2, STAY]


@pytest.mark.parametrize("late_heads_home", [True, False])
def test_a_robot_that_can_no_longer_arrive_heads_home(late_heads_home):
    # Robot 0 in the corner, 60 cells from its goal with 56 steps left, its way east free: with the
    # switch it takes the move that brings it closest (east; it cannot arrive any more); by room.md's
    # rule alone no move is on time and it may only stay, to the end of the episode.
    cells = [(0.15, 0.05), (4.55, 1.05), (4.85, 0.35)]
    env = _placed(RoomConfig(late_heads_home=late_heads_home), CORNER_SET, cells, t=128 - 56)
    assert int(env.horizon[0] - env.t[0] - env.distance_to_goal()[0, 0]) == -4
    expected = [True, False, False, False, False] if late_heads_home else [False, False, True, False, False]
    assert _moves(env)[0].tolist() == expected
    # the robots still on time keep their own masks
    other = _placed(RoomConfig(late_heads_home=not late_heads_home), CORNER_SET, cells, t=128 - 56)
    assert torch.equal(_moves(env)[1:], _moves(other)[1:])


def test_in_a_head_on_meeting_the_robot_with_more_slack_steps_aside():
    # Robots 0 and 1 meet head on at y = 0.55, each holding the other's only way closer to its
    # goal; robot 0 has 1 step of slack, robot 1 has 2: robot 1 steps aside (up or down),
    # spending its reserve, not back along robot 0's way (where they would meet again); robot 0 waits.
    sets = [[2.95, 5.45, 3.85, 0.55], [3.05, 5.15, 2.25, 0.55], [6.05, 5.45, 6.05, 0.55]]
    cells = [(2.95, 0.55), (3.05, 0.55), (6.05, 3.05)]
    env = _placed(RoomConfig(), sets, cells, t=0)
    assert env.distance_to_goal()[0, :2].tolist() == [9, 8]
    env.t[0] = int(env.horizon[0]) - 9 - 1
    assert (env.horizon[0] - env.t[0] - env.distance_to_goal()[0, :2]).tolist() == [1, 2]
    moves = _moves(env)
    assert moves[0].tolist() == [False, False, True, False, False]
    assert moves[1].tolist() == [False, False, False, True, True]
    off = _moves(_placed(RoomConfig(make_way=False), sets, cells, t=int(env.t[0])))
    assert off[1].tolist() == [False, False, True, False, False]  # per-robot masks: both wait, both late


def test_rate_aware_arrives_where_robots_parked_across_a_third_s_way():
    from risnoma.actors.room.policies import RateAwarePolicy

    for make_way, arrives in ((False, False), (True, True)):
        config = RoomConfig(make_way=make_way)
        report = run_episodes(config, RateAwarePolicy(config, quick=True), np.asarray([CORNER_SET]))[0]
        assert report.arrived is arrives, (make_way, report.steps, report.refused)
