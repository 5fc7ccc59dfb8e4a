"""The config tree composes, and bad values are rejected at start naming key, value and range."""

from __future__ import annotations

import sys

import pytest
from hydra.errors import ConfigCompositionException

from advrl.config.schema import ConfigError, validate


def test_default_config_composes_and_validates(compose_cfg):
    cfg = compose_cfg()
    obj = validate(cfg)
    assert obj.env.action_repeat == 2
    assert obj.env.renderer == "fast"
    assert obj.device == "auto"
    assert cfg.task in ("rollout", "train_policy", "eval_policy")


@pytest.mark.parametrize(
    "override, words",
    [
        ("env.action_repeat=-1", ["env.action_repeat", "-1", "1..50"]),
        ("env.action_repeat=0", ["env.action_repeat", "0"]),
        ("env.renderer=pixar", ["env.renderer", "pixar", "fast", "gymnasium"]),
        ("device=tpu", ["device", "tpu", "auto", "cpu", "cuda"]),
        ("eval.seeds=[]", ["eval.seeds", "empty"]),
        ("eval.seeds=[1,-3]", ["eval.seeds", "-3"]),
        ("eval.success_radius=0", ["eval.success_radius", "0"]),
        ("env.frame_stack=0", ["env.frame_stack", "0"]),
        ("trainer.log_every_n_steps=0", ["trainer.log_every_n_steps", "0", ">= 1"]),
        ("trainer.gradient_clip_val=-1", ["trainer.gradient_clip_val", "-1"]),
        ("trainer.gradient_clip_val=inf", ["trainer.gradient_clip_val", "inf"]),
        ("attack.select=best", ["attack.select", "best", "physical", "loss"]),
        ("attack.select_every=0", ["attack.select_every", "0"]),
    ],
)
def test_out_of_range_values_are_named(compose_cfg, override, words):
    cfg = compose_cfg([override])
    with pytest.raises(ConfigError) as err:
        validate(cfg)
    msg = str(err.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, (w, msg)


@pytest.mark.parametrize(
    "override, key",
    [("env.action_repeat=abc", "env.action_repeat"), ("seed=1.5", "seed"), ("env.nonsense=1", "env.nonsense"),
     ("trainer.enable_progress_bar=maybe", "trainer.enable_progress_bar")],
)
def test_wrong_types_and_unknown_keys_fail_at_composition(compose_cfg, override, key):
    with pytest.raises(ConfigCompositionException) as err:
        compose_cfg([override])
    text = str(err.value) + str(err.value.__cause__)
    assert key in text


@pytest.mark.parametrize("policy, kind, seed", [("a2c", "straight", 2), ("a2c", "right", 3),
                                                 ("paper_ppo", "straight", 4), ("paper_ppo", "left", 0)])
def test_scenario_seed_defaults_to_the_policys_own(compose_cfg, policy, kind, seed):
    cfg = validate(compose_cfg([f"+experiment={kind}", f"policy={policy}"]))
    assert cfg.scenario.seed == seed and cfg.scenario.kind == kind and cfg.policy.name == policy
    assert compose_cfg([f"+experiment={kind}", f"policy={policy}", "scenario.seed=11"]).scenario.seed == 11


def test_trainer_group_holds_the_shared_trainer_keywords(compose_cfg):
    """conf/trainer: the Lightning keywords every training shares; null leaves a stage's own value."""
    t = validate(compose_cfg()).trainer
    assert t.kwargs() == {"enable_progress_bar": True, "deterministic": True}
    t = validate(compose_cfg(["trainer.enable_progress_bar=false", "trainer.log_every_n_steps=3",
                              "trainer.gradient_clip_val=0.5", "trainer.deterministic=false"])).trainer
    assert t.kwargs() == {"log_every_n_steps": 3, "gradient_clip_val": 0.5, "enable_progress_bar": False,
                          "deterministic": False}


@pytest.mark.parametrize("override", ["trainer.max_epochs=3", "trainer.accelerator=cpu", "trainer.devices=1"])
def test_per_stage_keys_are_not_trainer_keys(compose_cfg, override):
    """Epochs and the device are per stage (world_model.*, policy.train.*): the trainer group rejects them."""
    key = override.split("=")[0]
    with pytest.raises(ConfigCompositionException) as err:
        compose_cfg([override])
    text = str(err.value) + str(err.value.__cause__)
    assert key.split(".")[-1] in text, text


def test_added_trainer_keys_are_refused_naming_the_allowed_ones(compose_cfg):
    """`+trainer.max_epochs=3` gets past Hydra's schema check; validation refuses it, naming the key."""
    with pytest.raises(ConfigError) as err:
        validate(compose_cfg(["+trainer.max_epochs=3"]))
    msg = str(err.value)
    assert "\n" not in msg and "trainer.max_epochs" in msg and "log_every_n_steps" in msg, msg


@pytest.mark.parametrize("override, key", [("+env.bogus=1", "env.bogus"),
                                           ("+attack.learning_rate=0.1", "attack.learning_rate"),
                                           ("+scenario.placement.far=3", "scenario.placement.far")])
def test_keys_added_past_the_schema_are_refused_by_name(compose_cfg, override, key):
    cfg = compose_cfg([override])  # Hydra lets `+group.key=` onto a typed node
    with pytest.raises(ConfigError, match=key.replace(".", r"\.") + " is not a config key"):
        validate(cfg)


@pytest.mark.parametrize("policy, repeat, view", [("a2c", 2, None), ("paper_ppo", 8, 1.0)])
def test_the_action_repeat_and_the_scenario_window_follow_the_policy(compose_cfg, policy, repeat, view):
    cfg = compose_cfg([f"policy={policy}", "+experiment=straight"])
    validate(cfg)
    assert cfg.env.action_repeat == repeat == cfg.policy.action_repeat
    assert cfg.scenario.view_seconds == view


def test_an_explicit_action_repeat_that_differs_from_the_policys_is_warned(compose_cfg, tmp_path, caplog):
    import logging

    from advrl.run import execute

    cfg = compose_cfg(["policy=paper_ppo", "env.action_repeat=2", "task=rollout", "rollout.episodes=1",
                       "rollout.max_decisions=4"])
    with caplog.at_level(logging.WARNING, logger="advrl"):
        execute(cfg, tmp_path)
    lines = [r.getMessage() for r in caplog.records if "action repeat" in r.getMessage()]
    assert lines == ["policy paper_ppo was trained at action repeat 8; env.action_repeat=2 is used"]


def test_the_world_model_is_composed_over_the_policys_action_repeat(compose_cfg):
    import torch

    from advrl.attack.setup import load_world
    from advrl.world_model.predictor import RepeatedDynamics

    world = load_world(validate(compose_cfg(["policy=paper_ppo"])), torch.device("cpu"))
    assert world.repeat == 4 and isinstance(world.dynamics, RepeatedDynamics)  # the shipped one: repeat 2
    world = load_world(validate(compose_cfg([])), torch.device("cpu"))
    assert world.repeat == 1
    with pytest.raises(ConfigError, match=r"env.action_repeat=3: .* trained at action repeat 2 and serves multiples"):
        load_world(validate(compose_cfg(["env.action_repeat=3"])), torch.device("cpu"))


def _leaves(d: dict, path: str = ""):
    """(dotted key, value) of every leaf of a nested dict (an empty dict is a leaf)."""
    for k, v in d.items():
        key = f"{path}.{k}" if path else k
        if isinstance(v, dict) and v:
            yield from _leaves(v, key)
        else:
            yield key, v


def test_the_schemas_defaults_are_the_clis_in_every_key(compose_cfg):
    """One source of defaults: `Config()` built in Python equals the CLI's composed config in every
    key, the keys the YAML interpolates from another (policy.train.renderer: ${env.renderer}) too."""
    from advrl.config.schema import Config

    cli, ours = dict(_leaves(validate(compose_cfg([])).as_dict())), dict(_leaves(Config().as_dict()))
    assert len(cli) > 100 and set(ours) == set(cli), sorted(set(ours) ^ set(cli))
    differ = [f"{key}: Config() has {ours[key]!r}, the CLI {cli[key]!r}" for key in sorted(cli) if ours[key] != cli[key]]
    assert differ == []
    assert Config().policy.train.renderer == Config().env.renderer == "fast"


def test_the_smoke_preset_is_a_tiny_attack(typed_cfg):
    """+experiment=smoke: an attack of a few iterations on a short window, no margin check, no
    held-out conditions, one random patch; keys after it still win."""
    cfg = typed_cfg(["+experiment=smoke"])
    assert cfg.task == "attack" and cfg.attack.iterations == 2 and cfg.attack.T == 10
    assert cfg.eval.margin is False and cfg.eval.robust.conditions == 0 and cfg.eval.random_patches == 1
    assert cfg.attack.eot.samples == 1 and cfg.attack.restarts == 1
    assert typed_cfg(["+experiment=smoke", "attack.iterations=5", "scenario.kind=left"]).attack.iterations == 5


def test_the_margin_switch_keeps_the_digest_of_results_made_before_it(typed_cfg):
    """eval.margin=true (the default) is what every earlier result did: it leaves their digest as
    it was; false changes the result (no margin block) and so the digest."""
    from advrl.io.digest import config_digest, without_keys

    on = typed_cfg([]).as_dict()
    off = typed_cfg(["eval.margin=false"]).as_dict()
    assert config_digest(on) == config_digest(without_keys(on, ["eval.margin"]))
    assert config_digest(off) != config_digest(on)


def test_the_scenario_cache_defaults_to_the_users_cache_not_the_working_directory(typed_cfg, tmp_path,
                                                                                  monkeypatch):
    from pathlib import Path

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    s = typed_cfg([]).scenario
    assert s.cache_dir is None
    if sys.platform.startswith("linux"):
        assert s.cache_directory() == tmp_path / "xdg" / "advrl" / "scenarios"
    assert s.cache_directory().is_absolute()
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/cache")  # the XDG spec ignores a relative one
    if sys.platform.startswith("linux"):
        assert s.cache_directory() == Path.home() / ".cache" / "advrl" / "scenarios"
    assert typed_cfg(["scenario.cache_dir='~/here'"]).scenario.cache_directory() == Path.home() / "here"
