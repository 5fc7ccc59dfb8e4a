"""The scenario finder on the shipped policy: windows of T decisions, and one start for a sweep over T."""

from __future__ import annotations

import re

import numpy as np
import pytest

from advrl.attack.scenario import ScenarioError, find_scenario, get_scenario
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

    from advrl.attack.scenario import AHEAD_STEP, place_phi
    from advrl.envs.road import phi_on_road, phi_pixels_in_view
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
    from advrl.attack.scenario import make_target
    from advrl.envs.road import on_road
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
    from advrl.envs.road import drives_backwards

    # a counter-clockwise circle of radius 50 as the env's track rows (alpha, beta, x, y)
    a = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    track = [(0.0, 0.0, 50 * np.cos(t), 50 * np.sin(t)) for t in a]
    # at (50, 0) the lap runs +y; heading 0 faces +y (forward = (-sin h, cos h)), pi faces -y
    poses = np.array([[50.0, 0.0, 0.0], [50.0, 0.0, np.pi], [0.0, 50.0, np.pi / 2], [0.0, 50.0, -np.pi / 2]])
    np.testing.assert_array_equal(drives_backwards(track, poses), [False, True, False, True])


def _standing_still(obs, env):
    return np.array([0.0, 0.0, 0.0], dtype=np.float32)  # no gas: every window is "straight" at min_speed -1


def test_the_finder_skips_a_window_where_the_benign_car_drives_the_lap_backwards(monkeypatch):
    """The case built directly (no long chaotic rollout): the car is set down at the start facing
    against the lap (gymnasium's Car built at the track's first angle + pi) and stands there, so
    every window has it facing the wrong way round; the same car facing the lap gets a window."""
    from gymnasium.envs.box2d import car_racing as gym_car_racing

    from advrl.attack.scenario import InfeasibleScenario

    es = EnvConfig(action_repeat=50, renderer="fast")  # 20 decisions an episode
    args = dict(min_start=2, min_speed=-1.0, max_decisions=20)
    assert find_scenario("straight", 2, 5, _standing_still, es, **args).start == 2

    car = gym_car_racing.Car

    class TurnedRound(car):
        def __init__(self, world, init_angle, init_x, init_y):
            super().__init__(world, init_angle + np.pi, init_x, init_y)

    monkeypatch.setattr(gym_car_racing, "Car", TurnedRound)
    with pytest.raises(InfeasibleScenario) as e:
        find_scenario("straight", 2, 5, _standing_still, es, **args)
    counts = dict((k, int(v)) for v, k in re.findall(r"(\d+) ([a-zA-Z ]+?)(?:,|\))", str(e.value)))
    assert counts["benign car driving backwards"] > 0, str(e.value)
    assert counts["no window of this kind"] == 0, str(e.value)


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


def test_the_target_ends_at_least_the_separation_from_the_benign_end(actor):
    """scenario.target_separation: the smallest bias whose end is that far from the benign car's
    end from the same start; none within T: one line naming the separation."""
    from advrl.attack.scenario import InfeasibleScenario, make_target

    es = EnvConfig(action_repeat=2, renderer="fast", frame_stack=4)
    scn = find_scenario("straight", 6, 25, actor, es, PlacementConfig(), max_decisions=150)
    apart = lambda tgt: float(np.hypot(*(tgt.pose[:2] - scn.benign_poses[-1][:2])))  # noqa: E731
    plain = make_target(scn, es, style="swerve")
    assert make_target(scn, es, style="swerve", separation=apart(plain) - 0.1).steer == plain.steer
    farther = make_target(scn, es, style="swerve", separation=apart(plain) + 0.5)
    assert abs(farther.steer) > abs(plain.steer) and apart(farther) >= apart(plain) + 0.5
    with pytest.raises(InfeasibleScenario, match="ends 500 units from the benign end") as e:
        make_target(scn, es, style="swerve", separation=500.0)
    assert "\n" not in str(e.value)


def test_the_target_separation_is_in_the_cache_key_and_refused_out_of_range(tmp_path):
    from advrl.attack.scenario import cache_path
    from advrl.config.schema import ConfigError, ScenarioConfig

    es = EnvConfig(action_repeat=2, renderer="fast", frame_stack=4)
    paths = {cache_path("straight", 6, 25, "p", es, None, tmp_path, separation=s) for s in (0.0, 6.0, 7.0)}
    assert len(paths) == 3
    assert cache_path("straight", 6, 25, "p", es, None, tmp_path) == cache_path(
        "straight", 6, 25, "p", es, None, tmp_path, separation=0.0), "0 (off) keeps the key made before it"
    with pytest.raises(ConfigError, match="scenario.target_separation"):
        ScenarioConfig(target_separation=-1.0)
