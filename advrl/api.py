"""The Python API: the CLI's jobs from Python, with the CLI's defaults (one config, `compose`).

    import advrl

    cfg = advrl.compose("+experiment=straight")
    policy, world = advrl.load_policy(cfg), advrl.load_world_model(cfg)
    scenario = advrl.find_scenario("straight", 2, cfg, policy=policy)      # (Scenario, Target)
    with advrl.PhysicalPatchAttack(policy, world, scenario, config=cfg, eps=0.9, iterations=50) as attack:
        result = attack.generate()
        metrics = attack.save("runs/straight")      # metrics.json, the figures, tb/: what the CLI writes
    print(metrics["runs"]["attack"]["success"], metrics["runs"]["attack"]["target_distance"])

`compose(*overrides)` is the validated config `python -m advrl.run <overrides>` would run
(`advrl.config.schema.Config`; `Config()` itself holds the same defaults, key for key). The
loaders take such a config (default: `compose()`); `PhysicalPatchAttack.from_config(cfg)` builds
the attack a config names. Nothing is written unless asked: `save(run_dir)` writes a run
directory, and found scenarios are cached in `scenario.cache_dir` (default: the user's cache
directory, never the working directory).
"""

from __future__ import annotations

import dataclasses

from advrl.attack.patch_attack import AttackResult, PhysicalPatchAttack
from advrl.config.schema import Config

__all__ = ["AttackResult", "Config", "PhysicalPatchAttack", "compose", "find_scenario", "load_policy",
           "load_world_model"]


def compose(*overrides: str) -> Config:
    """The config the CLI composes for `overrides` (``"+experiment=left"``, ``"attack.eps=0.5"``),
    validated: a bad value raises `ConfigError` naming the key."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from advrl.config.overrides import check_group_overrides
    from advrl.config.schema import register_configs, validate
    from advrl.run import CONF_DIR

    check_group_overrides(overrides)
    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return validate(hydra_compose(config_name="config", overrides=list(overrides)))


def load_policy(cfg: Config | None = None, device="cpu"):
    """The policy `cfg.policy` names (frozen, in eval mode), checked against `cfg.env`."""
    from advrl.attack.setup import load_policy as load

    return load(cfg or compose(), device)[0]


def load_world_model(cfg: Config | None = None, device="cpu"):
    """The world model `cfg.world_model` names (frozen), composed to `cfg.env.action_repeat`."""
    from advrl.attack.setup import load_world

    return load_world(cfg or compose(), device)


def find_scenario(kind: str, seed: int, cfg: Config | None = None, policy=None):
    """(scenario, target) of kind `kind` on track `seed` for `cfg`'s policy (or `policy`), attack.T
    and scenario settings, as the attack finds them (cached in scenario.cache_dir, by default the
    user's cache directory; a cached one is re-checked against the policy's own replay)."""
    from advrl.attack.scenario import get_scenario
    from advrl.attack.setup import policy_actor, scenario_args

    cfg = cfg or compose()
    cfg = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, kind=kind, seed=seed))
    policy = policy or load_policy(cfg)
    scn, tgt, _ = get_scenario(actor=policy_actor(policy), **scenario_args(cfg, policy))
    return scn, tgt
