"""The policy every role shares: the branching dueling Q-network and its greedy and explore
policies (`policy.network`), the action format and its checked conversions (`policy.actions`),
the actor-side arithmetic of Ape-X (`policy.priorities`), and the agent's settings both sides
must agree on (`policy.config.LearnerConfig`: the [learner] table). Actors, the learner, evaluation and
the simulator's baselines import it; it imports no role."""
