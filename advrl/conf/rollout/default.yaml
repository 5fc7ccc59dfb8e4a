# task=rollout: drive a few episodes and report the env's speed.
episodes: 2
max_decisions: 200
actor: random   # random | straight | expert
