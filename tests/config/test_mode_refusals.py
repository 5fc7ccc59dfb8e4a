"""What a mode cannot take is refused in one line naming the value and what is allowed:
attack.stop.after_success without the physical checks, and the gradient settings attack.mode=search
would silently ignore (the ensemble's search member leaves them to its gradient members)."""

from __future__ import annotations

import pytest

from advrl.config.schema import SIMULATED, ConfigError


def refusal(typed_cfg, overrides) -> str:
    with pytest.raises(ConfigError) as e:
        typed_cfg(["+experiment=straight", *overrides])
    assert "\n" not in str(e.value)
    return str(e.value)


@pytest.mark.parametrize("overrides", [["attack.mode=imagination"], ["attack.select=loss"]])
def test_after_success_names_every_mode_with_physical_checks(typed_cfg, overrides):
    message = refusal(typed_cfg, ["attack.stop.after_success=1", *overrides])
    assert message == ("attack.stop.after_success=1 needs the physical checks: allowed only with attack.select=physical "
                       "(attack.mode=closed_loop, search, digital or ensemble)")
    assert all(mode in message for mode in SIMULATED)


@pytest.mark.parametrize("overrides, message", [
    (["attack.restarts=3"], "attack.restarts=3 with attack.mode=search: allowed 1: the search starts once (its "
                            "budget is attack.queries)"),
    (["attack.patience=5"], "attack.patience=5 with attack.mode=search: allowed null: the search has no back-tracking "
                            "(attack.stop ends it early)"),
    (["attack.lr=0.05"], "attack.lr=0.05 with attack.mode=search: allowed null: the search takes no gradient step "
                         "(NES's is attack.search.lr)"),
])
def test_search_refuses_the_gradient_settings_it_would_ignore(typed_cfg, overrides, message):
    assert refusal(typed_cfg, ["attack.mode=search", *overrides]) == message


def test_the_ensembles_search_member_leaves_the_gradient_settings_to_its_gradient_members(typed_cfg):
    a = typed_cfg(["+experiment=straight", "attack.mode=ensemble", "attack.ensemble=[closed_loop,search]",
                   "attack.restarts=3", "attack.patience=5", "attack.lr=0.05"]).attack
    member = a.member("search")
    assert (member.mode, member.restarts, member.patience, member.lr) == ("search", 3, 5, 0.05)
    assert a.member("closed_loop").lr == 0.05
    plain = typed_cfg(["+experiment=straight", "attack.mode=search"]).attack
    assert (plain.restarts, plain.patience, plain.lr) == (1, None, None)
