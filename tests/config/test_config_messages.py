"""Messages name the key the user set (not one that follows it by interpolation), ranges read as
users write them, and no key is silently ignored: world_model.action_repeat is checked against
the world model, policy.action_repeat sets the env's, torch_threads=0 is refused."""

from __future__ import annotations

import json

import pytest
import torch

from advrl.config.schema import ConfigError, typed_key, validate


def refusal(cfg) -> str:
    with pytest.raises(ConfigError) as e:
        validate(cfg)
    assert "\n" not in str(e.value)
    return str(e.value)


def test_a_message_names_the_key_the_user_set(compose_cfg):
    # policy.train.seed: ${seed}, checked first (nested groups are built before the top level)
    assert refusal(compose_cfg(["seed=-1"])) == "seed=-1 is out of range: allowed >= 0"
    # env.action_repeat: ${policy.action_repeat}
    assert refusal(compose_cfg(["policy.action_repeat=99"])).startswith("policy.action_repeat=99 is out of range")
    assert refusal(compose_cfg(["env.action_repeat=99"])).startswith("env.action_repeat=99 is out of range")


def test_typed_key_follows_plain_interpolations_to_the_key_set(compose_cfg):
    cfg = compose_cfg([])
    assert typed_key(cfg, "policy.train.seed") == "seed"
    assert typed_key(cfg, "policy.train.action_repeat") == "policy.action_repeat"  # via env.action_repeat
    assert typed_key(compose_cfg(["env.action_repeat=4"]), "policy.train.action_repeat") == "env.action_repeat"
    assert typed_key(cfg, "scenario.seed") == "scenario.seed"  # an oc.select: the key itself
    assert typed_key(cfg, "attack.eps") == "attack.eps"


@pytest.mark.parametrize("overrides", [[], ["env.action_repeat=4"], ["policy=paper_ppo", "+experiment=left"]])
def test_the_typed_config_names_the_keys_as_typed_key_does(compose_cfg, overrides):
    """Tasks get the typed config: its `key` is `typed_key` of the composed one, and its data is
    the resolved config's (what run.json records and the digests hash)."""
    from omegaconf import OmegaConf

    cfg = compose_cfg(overrides)
    typed = validate(cfg)
    for key in ("policy.train.seed", "policy.train.action_repeat", "env.action_repeat", "scenario.seed", "attack.eps"):
        assert typed.key(key) == typed_key(cfg, key)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    # but the horizon and the start shift, which the typed config holds in decisions (from their seconds)
    resolved["attack"]["T"], resolved["attack"]["eot"]["start_shift"] = typed.attack.T, typed.attack.eot.start_shift
    assert typed.as_dict() == resolved


@pytest.mark.parametrize("override, message", [
    ("attack.eps=0", "attack.eps=0.0 is out of range: allowed 0 < eps <= 1"),
    ("attack.explore=1", "attack.explore=1.0 is out of range: allowed 0 < explore < 1"),
    ("eval.success_radius=0", "eval.success_radius=0.0 is out of range: allowed success_radius > 0"),
    ("attack.lr=-1", "attack.lr=-1.0 is out of range: allowed lr > 0"),
    ("policy.train.a2c_gamma=2", "policy.train.a2c_gamma=2.0 is out of range: allowed 0 <= a2c_gamma <= 1"),
    ("policy.train.bc_batch_size=0", "policy.train.bc_batch_size=0 is out of range: allowed 1..65536"),
])
def test_ranges_read_as_users_write_them(compose_cfg, override, message):
    assert refusal(compose_cfg([override])) == message


def test_torch_threads_0_is_refused(compose_cfg):
    assert refusal(compose_cfg(["torch_threads=0"])) == (
        "torch_threads=0 is out of range: allowed 1..1024 (the cores one job's torch may use; give their number)")
    assert validate(compose_cfg(["torch_threads=2"])).torch_threads == 2


def test_world_model_action_repeat_is_checked_against_the_world_model(compose_cfg):
    from advrl.attack.setup import load_world

    with pytest.raises(ConfigError) as e:
        load_world(validate(compose_cfg(["+experiment=straight", "world_model.action_repeat=4"])), torch.device("cpu"))
    assert str(e.value).startswith("world_model.action_repeat=4: the world model in ")
    assert "was trained at action repeat 2: set it to 2" in str(e.value)


def test_the_action_repeat_messages_name_the_key_set(compose_cfg):
    from advrl.attack.setup import load_policy

    with pytest.raises(ConfigError, match=r"^world_model.action_repeat=2 differs from policy.action_repeat=8: "):
        validate(compose_cfg(["task=collect", "policy.action_repeat=8"])).world_model_settings()
    with pytest.raises(ConfigError, match=r"^world_model.action_repeat=2 differs from env.action_repeat=8: "):
        validate(compose_cfg(["task=collect", "env.action_repeat=8"])).world_model_settings()
    with pytest.raises(ValueError, match=r"was trained with action_repeat=2, but this run has policy.action_repeat=4$"):
        load_policy(validate(compose_cfg(["policy.action_repeat=4"])), "cpu")
    with pytest.raises(ValueError, match=r"was trained with action_repeat=2, but this run has env.action_repeat=4$"):
        load_policy(validate(compose_cfg(["env.action_repeat=4"])), "cpu")


def test_policy_action_repeat_sets_the_env_action_repeat(compose_cfg, tmp_path):
    from advrl.run import execute

    out = execute(compose_cfg(["task=rollout", "rollout.episodes=1", "rollout.max_decisions=2",
                               "policy.action_repeat=4"]), tmp_path)
    assert out["action_repeat"] == 4 and out["episodes"][0]["frames"] == 8
    assert json.loads((tmp_path / "rollout.json").read_text())["action_repeat"] == 4
