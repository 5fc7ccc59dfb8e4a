"""Config fuzzing over the structured schemas: every value is accepted or rejected with a reason.

Hypothesis draws overrides for the schema's keys from a mix of good and bad values of every
kind; composition plus validation must either succeed or raise one of the two documented
errors (composition: Hydra/OmegaConf naming the key, or a one-line `ConfigError` for a config
group given something other than an option's name; validation: a one-line `ConfigError`
naming the key) -- never anything else.
"""

from __future__ import annotations

import dataclasses

import pytest
from hydra.errors import ConfigCompositionException
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from advrl.config.schema import Config, ConfigError, validate


def schema_keys(cls=Config, prefix=""):
    for f in dataclasses.fields(cls):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            yield from schema_keys(type(default), f"{prefix}{f.name}.")
        elif f.name != "policy":
            yield f"{prefix}{f.name}"


KEYS = sorted(schema_keys())
VALUES = st.one_of(
    st.integers(-10**6, 10**6).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(lambda x: repr(x)),
    st.sampled_from(["true", "false", "null", "abc", "''", "[]", "[1,2]", "[-1]", "{a: 1}", "fast",
                     "gymnasium", "cpu", "auto", "rollout", "1e309", "-0"]),
)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(KEYS), value=VALUES)
def test_any_override_is_accepted_or_rejected_with_its_key(compose_cfg, key, value):
    override = f"{key}={value}"
    try:
        cfg = compose_cfg([override])
    except ConfigCompositionException as e:
        text = f"{e} {e.__cause__}"
        assert key.split(".")[-1] in text or "override" in text.lower(), text
        return
    except ConfigError as e:  # a config group (task=0): check_group_overrides
        assert "\n" not in str(e) and str(e).startswith(override), (override, str(e))
        return
    try:
        validate(cfg)
    except ConfigError as e:
        msg = str(e)
        assert "\n" not in msg and key.split(".")[-1] in msg, (override, msg)


def test_keys_cover_every_group():
    groups = {k.split(".")[0] for k in KEYS}
    assert {"env", "rollout", "eval", "trainer", "logger", "task", "seed", "device"} <= groups
    assert len(KEYS) >= 15


@pytest.mark.parametrize("key", ["env.action_repeat", "seed", "eval.success_radius"])
def test_nan_and_inf_are_rejected(compose_cfg, key):
    for bad in ("nan", "inf", "-inf"):
        try:
            cfg = compose_cfg([f"{key}={bad}"])
        except ConfigCompositionException:
            continue
        with pytest.raises(ConfigError):
            validate(cfg)


@pytest.mark.parametrize("value", ["0", "-0", "1.5", "1e309", "nan", "true", "null", "[]", "[1]"])
def test_a_config_group_given_no_option_name_is_one_line_naming_it(compose_cfg, value):
    """Hydra's own error for these names neither the group nor its options (or, for [], selects none)."""
    with pytest.raises(ConfigError) as e:
        compose_cfg([f"task={value}"])
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"task={value} is not allowed") and "attack, collect" in msg


def test_a_group_sweep_with_a_bad_choice_is_refused_and_good_overrides_pass():
    from advrl.config.overrides import check_group_overrides

    with pytest.raises(ConfigError, match="env=carracing,1 is not allowed"):
        check_group_overrides(["env=carracing,1"])
    check_group_overrides(["task=attack,rollout", "+experiment=straight", "~logger", "seed=0", "attack.eps=1",
                           "env=glob(*)", "hydra/launcher=joblib", "not an override ]["])
