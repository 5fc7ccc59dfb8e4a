"""The config tree composes, and bad values are rejected at start naming key, value and range."""

from __future__ import annotations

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
        ("task=dance", ["task", "dance", "rollout"]),
        ("eval.seeds=[]", ["eval.seeds", "empty"]),
        ("eval.seeds=[1,-3]", ["eval.seeds", "-3"]),
        ("eval.success_radius=0", ["eval.success_radius", "0"]),
        ("env.frame_stack=0", ["env.frame_stack", "0"]),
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
    [("env.action_repeat=abc", "env.action_repeat"), ("seed=1.5", "seed"), ("env.nonsense=1", "env.nonsense")],
)
def test_wrong_types_and_unknown_keys_fail_at_composition(compose_cfg, override, key):
    with pytest.raises(ConfigCompositionException) as err:
        compose_cfg([override])
    text = str(err.value) + str(err.value.__cause__)
    assert key in text


@pytest.mark.parametrize("policy, kind, seed", [("a2c", "straight", 2), ("a2c", "right", 3),
                                                 ("paper_ppo", "straight", 4), ("paper_ppo", "left", 2)])
def test_scenario_seed_defaults_to_the_policys_own(compose_cfg, policy, kind, seed):
    from advrl.tasks.eval_policy import policy_config

    cfg = compose_cfg([f"+experiment={kind}", f"policy={policy}"])
    validate(cfg)
    assert cfg.scenario.seed == seed
    assert policy_config(cfg).name == policy  # the group's extra keys do not reach the network config
    assert compose_cfg([f"+experiment={kind}", f"policy={policy}", "scenario.seed=11"]).scenario.seed == 11
