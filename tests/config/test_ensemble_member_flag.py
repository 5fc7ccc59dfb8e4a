"""An ensemble member's attack.* carries that it is a member (`AttackConfig.member`): checked as
a member wherever it is rebuilt, the stand-alone mode's refusals kept, and no config key."""

from __future__ import annotations

import dataclasses

import pytest
from omegaconf import OmegaConf

from advrl.config.schema import ConfigError


def test_a_member_is_checked_as_a_member_by_the_flag_it_is_built_with(typed_cfg):
    a = typed_cfg(["+experiment=straight", "attack.mode=ensemble", "attack.restarts=3", "attack.lr=0.05"]).attack
    member = a.member("search")
    # rebuilt with the flag: the gradient members' settings accepted, as `member` accepts them
    again = dataclasses.replace(member, ensemble_member=True)
    assert (again.mode, again.restarts, again.lr) == ("search", 3, 0.05)
    # the same attack.* without it is a stand-alone search, which refuses them
    with pytest.raises(ConfigError, match=r"^attack\.restarts=3 with attack\.mode=search: allowed 1"):
        dataclasses.replace(member)


def test_the_member_flag_is_no_config_key(typed_cfg, compose_cfg):
    from advrl.config.schema import validate

    member = typed_cfg(["+experiment=straight", "attack.mode=ensemble"]).attack.member("search")
    assert "ensemble_member" not in dataclasses.asdict(member)
    assert "ensemble_member" not in OmegaConf.structured(member)  # config.yaml holds no such key
    with pytest.raises(ConfigError, match=r"^attack\.ensemble_member is not a config key"):
        validate(compose_cfg(["+attack.ensemble_member=true"]))
