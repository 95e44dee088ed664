"""One transition, declared once (`bus.wire.transition`): the env's specs agree with it, and a
transition walks from `RoomEnv.step` through the wire, the replay and the sample batch into
`DQNLoss` under the same keys, with no renaming."""

from __future__ import annotations

import torch

from risnoma.actors.room import RoomEnv, random_policy
from risnoma.bus.wire.codec import decode, encode
from risnoma.bus.wire.messages import RunDims, SampleBatch, TransitionBatch
from risnoma.bus.wire.transition import STEP_FIELDS, TRANSITION_FIELDS, TRANSITION_KEYS, as_transitions
from risnoma.learner.loss import Learner
from risnoma.learner.service import to_loss_batch
from risnoma.policy.config import LearnerConfig
from risnoma.policy.nstep import NStepReturns
from risnoma.policy.room_config import RoomConfig
from risnoma.replay.buffer import PrioritizedReplay
from risnoma.replay.config import ReplayConfig

ROOM = RoomConfig(elements=20)
DIMS = RunDims(ROOM.obs_dim, ROOM.nvec)


def test_the_env_specs_agree_with_the_declaration() -> None:
    env = RoomEnv(ROOM, batch_size=[3])
    specs = {
        "observation": env.observation_spec["observation"],
        "action_mask": env.observation_spec["action_mask"],
        "action": env.action_spec,
        ("next", "observation"): env.observation_spec["observation"],
        ("next", "action_mask"): env.observation_spec["action_mask"],
        ("next", "reward"): env.reward_spec,
        ("next", "done"): env.done_spec["done"],
        ("next", "terminated"): env.done_spec["terminated"],
    }
    assert set(specs) == {f.key for f in STEP_FIELDS}
    for f in STEP_FIELDS:
        spec = specs[f.key]
        assert tuple(spec.shape[1:]) == f.trailing(DIMS), f.name
        # the action is the env's MultiOneHot (int64) sent as bool: the same bits, an eighth of the bytes
        assert spec.dtype == (torch.int64 if f.name == "action" else f.dtype), f.name


def test_a_transition_walks_from_the_env_to_the_loss_under_one_set_of_keys() -> None:
    env = RoomEnv(ROOM, batch_size=[16], seed=1)
    policy = random_policy(ROOM, seed=2)
    td = env.reset()
    replay = PrioritizedReplay(ReplayConfig(capacity=1000, seed=0), DIMS)
    sent = []
    nstep = NStepReturns(3, 0.9)  # the actor's n-step window (`[learner] n_steps = 3`)
    for _ in range(7):
        out, td = env.step_and_maybe_reset(policy(td))
        step = nstep(as_transitions(out, STEP_FIELDS))  # the actor: the step's own TensorDict, cut to the keys
        if step is None:
            continue
        seq = len(sent)
        step.set("priority", torch.rand(16) + 0.1)
        step.set("weights_version", torch.full((16,), 5, dtype=torch.int64))
        step.set("demo", torch.arange(16) % 4 == 0)
        sent.append(step)
        wire = encode(TransitionBatch(step, "a0", seq))
        replay.add(decode(wire, TransitionBatch, DIMS))  # validated against the same declaration
    sample = decode(encode(replay.sample(32, "l0", 0)), SampleBatch, DIMS)
    assert set(sample.batch.data.keys(include_nested=True, leaves_only=True)) == set(TRANSITION_KEYS)
    stored = torch.cat(sent)
    row = int(sample.index[0])  # item key = insertion number: the row of what was sent
    for f in TRANSITION_FIELDS:
        if f.name != "priority":  # a sample carries the current priority
            assert torch.equal(sample.batch.data[f.key][0], stored[f.key][row]), f.name
    learner = Learner(LearnerConfig(hidden=(16,), demo_weight=1.0), ROOM.obs_dim, ROOM.nvec)
    assert stored["steps_to_next_obs"].min() >= 1 and stored["steps_to_next_obs"].max() <= 3
    metrics = learner.update(to_loss_batch(sample))  # DQNLoss reads the keys as they travelled
    assert torch.isfinite(torch.tensor(metrics["loss"])) and metrics["margin_loss"] >= 0
