"""CarRacing environment, its fast renderer, snapshots and the agent-view wrappers."""

ENV_ID = "advrl/CarRacing-v0"


def register_envs() -> None:
    """Register ``advrl/CarRacing-v0`` (same limits as gymnasium's CarRacing-v3); idempotent."""
    import gymnasium as gym

    if ENV_ID in gym.registry:
        return
    gym.register(
        id=ENV_ID,
        entry_point="advrl.envs.car_racing:CarRacingEnv",
        max_episode_steps=1000,
        reward_threshold=900,
    )
