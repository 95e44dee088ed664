"""The prioritized replay role (`risnoma replay`, entry point `replay.service.main`).

- `replay.config.ReplayConfig`: the role's settings (`[replay]` table / flags).
- `replay.limiter.RateLimiter`: Reverb-style MinSize + SampleToInsertRatio, on the sample side only.
- `replay.buffer.PrioritizedReplay`: torchrl's `TensorDictPrioritizedReplayBuffer` in bus messages,
  item keys for stale-safe priority updates, pickle-free checkpoints.
- `replay.service`: the process: ingest and validate, serve learners' demand, apply priorities,
  metrics, status file, periodic and shutdown checkpoints.
"""
