"""gymnasium's env checker accepts advrl/CarRacing-v0 (fast renderer) and its render skipping."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import advrl  # noqa: F401  (registers advrl/CarRacing-v0)


def test_check_env_fast_renderer():
    env = gym.make("advrl/CarRacing-v0").unwrapped
    assert env.renderer == "fast"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # e.g. the action space is not symmetric: gymnasium's own
        check_env(env, skip_render_check=False)
    env.close()


def test_skip_next_render_returns_fresh_previous_frame():
    env = gym.make("advrl/CarRacing-v0")
    obs, _ = env.reset(seed=0)
    a = np.array([0.0, 0.5, 0.0], dtype=np.float32)
    drawn, *_ = env.step(a)
    env.unwrapped.skip_next_render()
    skipped, *_ = env.step(a)
    assert np.array_equal(skipped, drawn) and not np.shares_memory(skipped, drawn)
    again, *_ = env.step(a)
    assert again.shape == (96, 96, 3) and again.dtype == np.uint8
