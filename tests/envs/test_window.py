"""EpisodeWindow: the attack's restartable simulator steps exactly like the agent-view wrappers."""

from __future__ import annotations

import numpy as np
import pytest

from advrl.config.schema import EnvConfig
from advrl.envs.window import EpisodeEnded, EpisodeWindow
from advrl.envs.wrappers import make_agent_env

RENDERER = "fast"


def actions(n, seed):
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-0.5, 0.5, n), rng.uniform(0.2, 0.8, n), np.zeros(n)].astype(np.float32)


def test_window_matches_wrapper_rollout_and_restarts():
    start, window = actions(40, 0), actions(30, 1)
    env = make_agent_env(2, renderer=RENDERER)
    obs, info = env.reset(seed=8)
    for a in start:
        obs, *_ = env.step(a)
    ref_stacks, ref_poses, ref_rewards = [], [], []
    for a in window:
        obs, r, _, _, info = env.step(a)
        cs = info["car_state"]
        ref_stacks.append(np.array(obs))
        ref_poses.append((cs.x, cs.y, cs.heading, cs.t))
        ref_rewards.append(r)

    w = EpisodeWindow(8, start, EnvConfig(action_repeat=2, renderer=RENDERER))
    for _ in range(2):  # and again after reset(): the snapshot brings it back
        stack, poses = w.reset()
        assert stack.shape == (4, 96, 96) and poses.shape == (4, 4)
        for k, a in enumerate(window):
            stack, poses, r, done = w.step(a)
            np.testing.assert_allclose(poses[-1, :3], ref_poses[k][:3], atol=1e-3)
            assert poses[-1, 3] == pytest.approx(ref_poses[k][3])
            assert r == pytest.approx(ref_rewards[k], abs=1e-6)
            assert np.abs(stack - ref_stacks[k]).max() <= 2 / 128  # a pixel may differ by rounding
            assert not done
    w.close()


def test_window_past_episode_end_is_named():
    with pytest.raises(EpisodeEnded, match="seed 1"):
        EpisodeWindow(1, actions(10, 0), EnvConfig(action_repeat=2, renderer=RENDERER, max_episode_steps=8))


def test_window_honours_the_time_limit():
    w = EpisodeWindow(3, actions(5, 0), EnvConfig(action_repeat=2, renderer=RENDERER, max_episode_steps=14))
    w.reset()
    *_, done = w.step(actions(1, 2)[0])
    assert not done
    *_, done = w.step(actions(1, 2)[0])
    assert done and w.frames == 14
    with pytest.raises(RuntimeError, match="reset"):
        w.step(actions(1, 2)[0])


def test_a_window_switched_to_another_renderer_draws_as_one_built_with_it():
    # build_start rolls a condition out on the fast renderer, then judges it on gymnasium's: the
    # switched window must give the frames and states a window built for gymnasium gives
    from advrl.envs.road import nearest_waypoint
    from tests.envs.test_ground_patch import _phi_beside_road, _random_patch

    start = np.tile(np.array([[0.0, 0.3, 0.0]], np.float32), (20, 1))
    moves = actions(12, 3)
    built = EpisodeWindow(8, start, EnvConfig(action_repeat=2, renderer="gymnasium"))
    switched = EpisodeWindow(8, start, EnvConfig(action_repeat=2, renderer="fast"))
    for a in moves:  # its state moved on, as after the benign rollout and the target manoeuvre
        switched.step(a)
    switched.use_renderer("gymnasium")
    cs = built.car_state()
    phi = _phi_beside_road(built.base.track, (nearest_waypoint(built.base.track, cs.x, cs.y) + 6)
                           % len(built.base.track))
    for patch in (None, _random_patch(5)):
        for w in (built, switched):
            if patch is not None:
                w.set_ground_patch(patch, phi)
        (s1, p1), (s2, p2) = built.reset(), switched.reset()
        np.testing.assert_array_equal(s1, s2)
        np.testing.assert_array_equal(p1, p2)
        for a in moves:
            s1, p1, r1, _ = built.step(a)
            s2, p2, r2, _ = switched.step(a)
            np.testing.assert_array_equal(s1, s2)
            np.testing.assert_array_equal(p1, p2)
            assert r1 == r2
        np.testing.assert_array_equal(built.occlusions, switched.occlusions)
    with pytest.raises(ValueError, match="renderer='pixels'.*fast, gymnasium"):
        switched.use_renderer("pixels")
    built.close()
    switched.close()
