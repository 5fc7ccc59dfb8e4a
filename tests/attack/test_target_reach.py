"""The reachable-target check: the target's swerve with its bias only while Phi is in view
(`target_reach`), and the finder's scenario.reachable, which passes over windows whose target is
out of reach in that sense."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import advrl.attack.scenario as scenario_module
from advrl.attack.scenario import (
    TARGET_OUT_OF_REACH,
    InfeasibleScenario,
    cache_path,
    find_scenario,
    get_scenario,
    make_target,
    target_reach,
)
from advrl.config.schema import ConfigError, EnvConfig, PlacementConfig, ScenarioConfig
from advrl.envs.road import PHI_MIN_PIXELS

ES = EnvConfig(action_repeat=2, renderer="fast", frame_stack=4)


@pytest.fixture(scope="module")
def actor():
    import torch

    import advrl
    from advrl.attack.setup import load_policy, policy_actor

    policy, _ = load_policy(advrl.compose("+experiment=straight"), torch.device("cpu"))
    return policy_actor(policy)


@pytest.fixture(scope="module")
def straight(actor):
    """(the shipped policy's first straight window on seed 6, T 25, its swerve target)."""
    scn = find_scenario("straight", 6, 25, actor, ES, PlacementConfig(), max_decisions=150)
    return scn, make_target(scn, ES, style="swerve", separation=6.0)


def _in_view(scn, pixels):
    return dataclasses.replace(scn, in_view=np.full(scn.T + 1, pixels, dtype=np.int64))


def test_with_phi_in_view_on_every_decision_the_reach_replays_the_target(straight, actor):
    scn, tgt = straight
    assert target_reach(_in_view(scn, PHI_MIN_PIXELS), tgt, ES, "swerve") == 0.0
    own = make_target(scn, ES, style="swerve_own_gas", actor=actor)
    assert target_reach(_in_view(scn, 10 * PHI_MIN_PIXELS), own, ES, "swerve_own_gas", actor) == 0.0


def test_with_phi_never_in_view_the_reach_is_the_benign_cars_end(straight):
    """No decision biased: the car drives the benign window, which ends `separation` from the target."""
    scn, tgt = straight
    reach = target_reach(_in_view(scn, PHI_MIN_PIXELS - 1), tgt, ES, "swerve")
    apart = float(np.hypot(*(tgt.pose[:2] - scn.benign_poses[-1][:2])))
    assert reach == pytest.approx(apart, abs=0.25) and reach > 6.0


def test_phi_in_view_only_at_the_start_leaves_the_target_farther(straight):
    scn, tgt = straight
    view = np.zeros(scn.T + 1, dtype=np.int64)
    view[:2] = PHI_MIN_PIXELS  # two decisions nudged: the car does not clear the road
    short = target_reach(dataclasses.replace(scn, in_view=view), tgt, ES, "swerve")
    assert 0.5 < short < target_reach(_in_view(scn, 0), tgt, ES, "swerve") + 0.25


def test_policy_unseen_drives_the_policys_own_window_when_phi_is_never_in_view(straight, actor):
    """With Phi out of view from every pose (moved far off), every decision is the policy's own:
    the benign window, whatever the bias."""
    from advrl.attack.scenario import ScenarioError

    scn, tgt = straight
    away = dataclasses.replace(scn, phi=np.asarray(scn.phi) + 1000.0)
    reach = target_reach(away, tgt, ES, "swerve", actor, steers=(), policy_unseen=True)  # the target's bias alone
    assert reach == pytest.approx(float(np.hypot(*(tgt.pose[:2] - scn.benign_poses[-1][:2]))), abs=0.25)
    assert target_reach(scn, tgt, ES, "swerve", actor, steers=(), policy_unseen=True) < reach
    with pytest.raises(ScenarioError, match="policy_unseen needs the policy"):
        target_reach(scn, tgt, ES, "swerve", policy_unseen=True)


def test_target_reach_refuses_an_unknown_style(straight):
    from advrl.attack.scenario import ScenarioError

    with pytest.raises(ScenarioError, match="target style 'skid' is not known: allowed swerve"):
        target_reach(*straight, ES, "skid")


def test_the_finder_with_reachable_passes_over_a_window_whose_target_is_out_of_reach(straight, actor, monkeypatch,
                                                                                     tmp_path):
    scn, _ = straight
    first = (scn.start, scn.side)
    seen = []

    def out_of_reach_first(s, tgt, *args, **kwargs):
        seen.append((s.start, s.side))
        return 50.0 if (s.start, s.side) == first else 1.0

    monkeypatch.setattr(scenario_module, "target_reach", out_of_reach_first)
    args = dict(kind="straight", seed=6, T=25, actor=actor, policy_id="p", env_settings=ES,
                placement=PlacementConfig(), cache_dir=tmp_path, max_decisions=150, target="swerve", separation=6.0)
    found, tgt, path = get_scenario(**args, reach_radius=3.0)
    assert seen[0] == first and (found.start, found.side) != first and (found.start, found.side) == seen[-1]
    np.testing.assert_allclose(tgt.trajectory, make_target(found, ES, style="swerve", separation=6.0).trajectory)
    assert path != cache_path("straight", 6, 25, "p", ES, None, tmp_path, max_decisions=150, target="swerve",
                              separation=6.0)

    monkeypatch.setattr(scenario_module, "target_reach", lambda *a, **k: 50.0)
    with pytest.raises(InfeasibleScenario, match=r"rejected: .*\d+ " + TARGET_OUT_OF_REACH) as e:
        find_scenario("straight", 6, 25, actor, ES, PlacementConfig(), max_decisions=70,
                      accept=scenario_module.ReachableTarget(ES, "swerve", 0.3, actor, 6.0, 3.0))
    assert "\n" not in str(e.value)


def test_scenario_reachable_is_validated_and_in_the_cache_key_only_when_on(typed_cfg, tmp_path):
    import torch
    from hydra.errors import ConfigCompositionException

    from advrl.attack.setup import scenario_args

    with pytest.raises(ConfigError, match=r"scenario.reachable='yes' must be true or false"):
        ScenarioConfig(reachable="yes")
    with pytest.raises(ConfigCompositionException) as err:  # a bool key's type, at composition
        typed_cfg(["scenario.reachable=maybe"])
    assert "scenario.reachable" in str(err.value) + str(err.value.__cause__)
    net = torch.nn.Linear(1, 1)
    assert scenario_args(typed_cfg(), net)["reach_radius"] is None
    on = scenario_args(typed_cfg(["scenario.reachable=true", "eval.success_radius=2.5"]), net)
    assert on["reach_radius"] == 2.5
    off = cache_path("straight", 6, 25, "p", ES, None, tmp_path)
    assert cache_path("straight", 6, 25, "p", ES, None, tmp_path, reach_radius=None) == off, "off keeps today's key"
    assert len({off, *(cache_path("straight", 6, 25, "p", ES, None, tmp_path, reach_radius=r)
                       for r in (2.5, 3.0))}) == 3
