"""Driving policies: the paper's Beta actor-critic CNN, its checkpoints, and how ours is trained.

- `networks`: `BetaActorCritic` (the paper PPO's layout and parameter names), action mapping.
- `checkpoint`: `load_policy(name, checkpoint, device)` for ``a2c`` / ``paper_ppo``, verified saves.
- `expert`: a privileged pure-pursuit driver (reads the track), the teacher.
- `bc`: expert / DAgger rollouts and the behaviour-cloning Lightning module.
- `a2c`: A2C as a Lightning module (vector envs, GAE, one readable update).
- `train`: `train_policy` (expert -> BC -> A2C) and `evaluate_policy`.
- `config`: `PolicyConfig`, `PolicyTrainConfig` (the ``policy`` config group).
"""
