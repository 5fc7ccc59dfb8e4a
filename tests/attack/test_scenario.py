"""The scenario finder on the shipped policy: windows of T decisions, and one start for a sweep over T."""

from __future__ import annotations

import numpy as np
import pytest

from advrl.attack.scenario import EnvSettings, ScenarioError, find_scenario
from advrl.config.schema import PlacementConfig


@pytest.fixture
def actor(compose_cfg):
    import torch

    from advrl.tasks.attack import policy_actor
    from advrl.tasks.eval_policy import load_configured_policy

    cfg = compose_cfg(["+experiment=straight"])
    policy, _, _ = load_configured_policy(cfg, torch.device("cpu"))
    return policy_actor(policy)


def test_a_window_of_T_decisions_and_window_T_gives_the_longer_windows_start(actor):
    es = EnvSettings(action_repeat=2, renderer="fast", frame_stack=4)
    short = find_scenario("straight", 6, 10, actor, es, PlacementConfig(), max_decisions=120)
    assert short.start >= 30 and short.benign_poses.shape == (11, 3) and short.benign_actions.shape == (10, 3)
    assert abs(short.heading_change) < 0.15
    long = find_scenario("straight", 6, 30, actor, es, PlacementConfig(), max_decisions=120)
    same = find_scenario("straight", 6, 10, actor, es, PlacementConfig(), max_decisions=120, window_T=30)
    assert same.start == long.start and same.T == 10
    assert same.benign_poses.shape == (11, 3)
    np.testing.assert_allclose(same.benign_poses, long.benign_poses[:11])
    np.testing.assert_allclose(same.phi, long.phi)


def test_window_T_below_T_is_refused_by_name(actor):
    es = EnvSettings(action_repeat=2, renderer="fast", frame_stack=4)
    with pytest.raises(ScenarioError, match=r"scenario.window_T=5 is below attack.T=10"):
        find_scenario("straight", 6, 10, actor, es, PlacementConfig(), max_decisions=60, window_T=5)
