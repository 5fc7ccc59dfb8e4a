"""Shared by the world-model tasks: the `world_model.*` config as the plain dataclass."""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from advrl.config.checks import ConfigError


def world_model_config(cfg: DictConfig):
    from advrl.world_model.config import WorldModelConfig

    d = OmegaConf.to_container(cfg.world_model, resolve=True)
    d.pop("checkpoint", None)
    d.pop("data_dir", None)
    wm = WorldModelConfig.from_dict(d)
    if wm.action_repeat != cfg.env.action_repeat:
        raise ConfigError(f"world_model.action_repeat={wm.action_repeat} differs from env.action_repeat="
                          f"{cfg.env.action_repeat}: allowed only equal values (one action repeat everywhere)")
    return wm
