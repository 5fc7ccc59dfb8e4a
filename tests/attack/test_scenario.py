"""The scenario finder on the shipped policy: windows of T decisions, and one start for a sweep over T."""

from __future__ import annotations

import re

import numpy as np
import pytest

from advrl.attack.scenario import ScenarioError, find_scenario, get_scenario, torch_threads
from advrl.config.schema import EnvConfig, PlacementConfig


@pytest.fixture
def actor(compose_cfg):
    import torch

    from advrl.attack.setup import load_policy, policy_actor
    from advrl.config.schema import validate

    policy, _ = load_policy(validate(compose_cfg(["+experiment=straight"])), torch.device("cpu"))
    return policy_actor(policy)


def test_a_window_of_T_decisions_and_window_T_gives_the_longer_windows_start(actor):
    es = EnvConfig(action_repeat=2, renderer="fast", frame_stack=4)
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
    es = EnvConfig(action_repeat=2, renderer="fast", frame_stack=4)
    with pytest.raises(ScenarioError, match=r"scenario.window_T=5 is below attack.T=10"):
        find_scenario("straight", 6, 10, actor, es, PlacementConfig(), max_decisions=60, window_T=5)


def test_max_ahead_places_phi_where_it_stays_in_view_longest(actor):
    from dataclasses import replace

    from advrl.attack.scenario import AHEAD_STEP, phi_on_road, phi_pixels_in_view, place_phi
    from advrl.envs.wrappers import make_agent_env

    es = EnvConfig(action_repeat=2, renderer="fast", frame_stack=4)
    near = PlacementConfig(ahead=12.0, max_ahead=None)
    fixed = find_scenario("straight", 6, 25, actor, es, near, max_decisions=150)
    assert fixed.meta["ahead"] == 12.0
    searched = find_scenario("straight", 6, 25, actor, es, replace(near, max_ahead=36.0), max_decisions=150)
    candidates = list(np.arange(12.0, 36.0 + 1e-9, AHEAD_STEP))
    assert searched.meta["ahead"] in candidates
    # at the window found, every candidate distance's pixels in view: the chosen one is the
    # nearest within 5% of the best
    env = make_agent_env(2, "fast", 4)
    env.reset(seed=6)
    times = np.full(26, 5.0)
    score = {}
    for ahead in candidates:
        phi = place_phi(env, searched.benign_poses[0], searched.side, replace(near, ahead=float(ahead)))
        if not phi_on_road(env, phi):
            score[ahead] = float(phi_pixels_in_view(phi, searched.benign_poses, times).sum())
    env.close()
    best = max(score.values())
    assert searched.meta["ahead"] == min(a for a, v in score.items() if v >= 0.95 * best)
    assert score[searched.meta["ahead"]] >= 0.95 * best
    if searched.start == fixed.start:
        assert score[searched.meta["ahead"]] >= score.get(12.0, 0.0)


def test_max_ahead_below_ahead_is_refused_by_name():
    from advrl.config.schema import ConfigError

    with pytest.raises(ConfigError, match=r"scenario.placement.max_ahead"):
        PlacementConfig(ahead=24.0, max_ahead=20.0)


def test_targets_leave_the_road_and_own_gas_takes_the_policys_pedals(actor):
    from advrl.attack.scenario import make_target, on_road
    from advrl.envs.wrappers import make_agent_env

    es = EnvConfig(action_repeat=2, renderer="fast", frame_stack=4)
    scn = find_scenario("straight", 6, 25, actor, es, PlacementConfig(), max_decisions=150)
    env = make_agent_env(2, "fast", 4)
    env.reset(seed=6)
    swerve = make_target(scn, es, style="swerve")
    own = make_target(scn, es, style="swerve_own_gas", actor=actor)
    for tgt in (swerve, own):
        assert tgt.trajectory.shape == (26, 3) and tgt.frames.shape == (4, 96, 96)
        assert not on_road(env, tgt.pose[:2]) and 1 <= tgt.off_road_at <= 25
    env.close()
    np.testing.assert_allclose(swerve.trajectory[0], own.trajectory[0])

    def coasting(obs, env):  # its steering is not used: only the pedals count
        return np.array([1.0, 0.0, 0.0], dtype=np.float32)

    slow = make_target(scn, es, style="swerve_own_gas", actor=coasting)
    travelled = lambda tgt: np.linalg.norm(np.diff(tgt.trajectory[:, :2], axis=0), axis=1).sum()  # noqa: E731
    assert travelled(slow) < 0.9 * travelled(swerve), "the actor's pedals (no gas) shorten the manoeuvre"
    with pytest.raises(ScenarioError, match="swerve_own_gas"):
        make_target(scn, es, style="swerve_own_gas")


def test_drives_backwards_compares_the_cars_facing_with_the_tracks_direction():
    from advrl.attack.scenario import drives_backwards

    # a counter-clockwise circle of radius 50 as the env's track rows (alpha, beta, x, y)
    a = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    track = [(0.0, 0.0, 50 * np.cos(t), 50 * np.sin(t)) for t in a]
    # at (50, 0) the lap runs +y; heading 0 faces +y (forward = (-sin h, cos h)), pi faces -y
    poses = np.array([[50.0, 0.0, 0.0], [50.0, 0.0, np.pi], [0.0, 50.0, np.pi / 2], [0.0, 50.0, -np.pi / 2]])
    np.testing.assert_array_equal(drives_backwards(track, poses), [False, True, False, True])


def test_the_finder_skips_a_window_where_the_benign_car_drives_the_lap_backwards(actor):
    """Seed 102: our agent spins round and drives a right turn the wrong way round the lap (found
    on the benchmark: the window at decision 258 had Phi behind the car and the target on the
    other side of the road). Measured: no right window is left on this seed (38 rejected)."""
    import gymnasium as gym

    from advrl.attack.scenario import drives_backwards

    es = EnvConfig(action_repeat=2, renderer="fast", frame_stack=4)
    env = gym.make("CarRacing-v3")
    env.reset(seed=102)
    track = env.unwrapped.track
    env.close()
    # at one thread, as get_scenario runs the finder: 450 decisions of a policy are chaotic in the
    # last bits of its actions, which depend on the thread count
    try:
        with torch_threads(1):
            scn = find_scenario("right", 102, 25, actor, es, PlacementConfig(), max_decisions=450)
    except ScenarioError as e:
        assert re.search(r"[1-9]\d* benign car driving backwards", str(e)), str(e)
    else:
        assert scn.start != 258
        assert not drives_backwards(track, scn.benign_poses).any()


def test_get_scenario_runs_the_policy_at_one_thread_and_restores_the_count(tmp_path):
    import torch

    seen = []

    def actor(obs, env):
        seen.append(torch.get_num_threads())
        return np.array([0.0, 0.5, 0.0], dtype=np.float32)

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        es = EnvConfig(action_repeat=2, renderer="fast", frame_stack=4)
        with pytest.raises(ScenarioError):  # full gas, no steering: no left window in 40 decisions
            get_scenario("left", 6, 5, actor, "gas", es, PlacementConfig(), tmp_path, max_decisions=40)
        assert seen and set(seen) == {1}
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_a_window_ends_before_the_episode_does():
    """At a long action repeat an episode is short (125 decisions at 8): a window reaching its last
    decision would end the episode inside the attack; the finder never returns one."""
    from advrl.attack.scenario import InfeasibleScenario, find_scenario

    def straight(obs, env):
        return np.array([0.0, 0.0, 0.0], dtype=np.float32)  # stands still: every window is "straight"

    es = EnvConfig(action_repeat=50, renderer="fast")  # 20 decisions an episode
    scn = find_scenario("straight", 2, 5, straight, es, min_start=14, min_speed=-1.0)
    assert scn.start == 14  # its last decision is the episode's 19th of 20
    with pytest.raises(InfeasibleScenario):  # the only later start would end with the episode
        find_scenario("straight", 2, 5, straight, es, min_start=15, min_speed=-1.0)
