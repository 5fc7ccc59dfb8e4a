"""Shared by the world-model tasks: the `world_model.*` config as the plain dataclass."""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from advrl.config.checks import ConfigError
from advrl.config.schema import typed_key


def world_model_config(cfg: DictConfig):
    from advrl.world_model.config import WorldModelConfig

    d = OmegaConf.to_container(cfg.world_model, resolve=True)
    d.pop("checkpoint", None)
    d.pop("data_dir", None)
    wm = WorldModelConfig.from_dict(d)
    if wm.action_repeat != cfg.env.action_repeat:
        raise ConfigError(f"{typed_key(cfg, 'world_model.action_repeat')}={wm.action_repeat} differs from "
                          f"{typed_key(cfg, 'env.action_repeat')}={cfg.env.action_repeat}: allowed only equal values "
                          f"(one action repeat everywhere)")
    return wm
