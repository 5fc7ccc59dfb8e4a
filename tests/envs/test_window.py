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
