"""The D3QN learner: branching dueling Q-network, torchrl DQNLoss, prioritized replay,
single-process training, checkpoints and evaluation.

Reused by the distributed learner (`learner.service`):
- `policy.config.LearnerConfig`: the learner's settings (algo switches dqn|double|dueling|d3qn);
- `learner.loss.Learner(cfg, obs_dim, nvec, seed)`: `.update(batch) -> metrics` (writes
  "priority" = |TD error| into the batch), `.policy` (greedy masked TensorDict policy),
  `.net` (its state_dict is what actors load), `.state_tensors()` / `.load_state(...)`;
- the network and its policies are the shared `policy` package (`policy.network`);
- `learner.checkpoint`: `save_checkpoint`, `load_checkpoint` (safetensors + JSON);
"""
