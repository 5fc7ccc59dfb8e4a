"""Config fuzzing over the structured schemas: every value is accepted or rejected with a reason.

Hypothesis draws overrides for the schema's keys from a mix of good and bad values of every
kind; composition plus validation must either succeed or raise one of the two documented
errors (composition: Hydra/OmegaConf naming the key; validation: a one-line `ConfigError`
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
