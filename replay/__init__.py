"""The prioritized replay role (`risnoma replay`, entry point `replay.service.main`).

- `replay.config.ReplayConfig`: the role's settings (`[replay]` table / flags).
- `replay.limiter.RateLimiter`: Reverb-style MinSize + SampleToInsertRatio, on the sample side only.
- `replay.buffer.PrioritizedReplay`: torchrl's `TensorDictPrioritizedReplayBuffer` in bus messages,
  item keys for stale-safe priority updates, pickle-free checkpoints.
- `replay.log.DurableLog`, `replay.held.HeldSeqs`: the write-ahead log and what each actor's
  stream holds.
- `replay.store.ReplayStore`: the state without the bus: validate and apply transitions and
  priority updates, the log's records, checkpoints, restore and replay after a crash.
- `replay.service`: the process: the store on the bus (subscribers, learners' demand, samples,
  acknowledgements), metrics, status file, periodic and shutdown checkpoints.
"""
