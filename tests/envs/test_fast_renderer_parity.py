"""The fast renderer draws what gymnasium's renderer draws, frame by frame.

Two envs, ``renderer="fast"`` and ``renderer="gymnasium"``, run the same seed and the same
actions (tests/envs/driving.py: the zoom animation of the first second, driving along the
track, a spin off onto the grass, braking, random actions). The physics is the same code, so the
car poses must match exactly; the frames are compared in grey levels (0.299 R + 0.587 G +
0.114 B).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import advrl  # noqa: F401  (registers advrl/CarRacing-v0)
from advrl.envs.fast_renderer import FastRenderer
from tests.envs.driving import mixed_driving

GRAY = np.array([0.299, 0.587, 0.114])
FRAMES = 500
SEEDS = (0, 1, 2, 3, 4)
MAX_MEAN_ABS = 3.0  # grey levels of 255, over all frames
MIN_WITHIN_16 = 0.95  # fraction of pixels within 16 grey levels, over all frames
MAX_FRAME_MEAN_ABS = 8.0  # the worst single frame stays sane too


def _gray(frame: np.ndarray) -> np.ndarray:
    return frame.astype(np.float64) @ GRAY


def _run_pair(seed: int, frames: int = FRAMES) -> tuple[np.ndarray, np.ndarray]:
    """Per frame (including reset's): mean |grey diff| and fraction of pixels within 16."""
    fast = gym.make("advrl/CarRacing-v0", renderer="fast")
    ref = gym.make("advrl/CarRacing-v0", renderer="gymnasium")
    obs_f, _ = fast.reset(seed=seed)
    obs_r, _ = ref.reset(seed=seed)
    script = mixed_driving(fast, seed)
    means, within = [], []
    for i in range(frames + 1):
        if i:
            action = next(script)
            obs_f, _, term_f, trunc_f, _ = fast.step(action)
            obs_r, _, term_r, trunc_r, _ = ref.step(action)
            assert (term_f, trunc_f) == (term_r, trunc_r)
        hull_f, hull_r = fast.unwrapped.car.hull, ref.unwrapped.car.hull
        assert tuple(hull_f.position) == tuple(hull_r.position) and hull_f.angle == hull_r.angle, (
            f"pose differs at frame {i}"
        )
        assert obs_f.shape == obs_r.shape == (96, 96, 3) and obs_f.dtype == np.uint8
        d = np.abs(_gray(obs_f) - _gray(obs_r))
        means.append(d.mean())
        within.append((d <= 16).mean())
        if i and (term_f or trunc_f):
            break
    fast.close()
    ref.close()
    return np.array(means), np.array(within)


def test_parity_with_gymnasium_renderer():
    means, within = [], []
    for seed in SEEDS:
        m, w = _run_pair(seed)
        assert len(m) == FRAMES + 1, f"seed {seed}: the episode ended early"
        print(
            f"seed {seed}: mean |diff| {m.mean():.3f}, within 16: {100 * w.mean():.2f}%, worst frame {m.max():.2f} at {m.argmax()}"
        )
        means.append(m)
        within.append(w)
    means, within = np.concatenate(means), np.concatenate(within)
    print(
        f"all: mean |diff| {means.mean():.3f}, within 16: {100 * within.mean():.2f}%, worst frame {means.max():.2f}"
    )
    assert means.mean() <= MAX_MEAN_ABS
    assert within.mean() >= MIN_WITHIN_16
    assert means.max() <= MAX_FRAME_MEAN_ABS


def test_frame_is_fresh_uint8_and_tracks_tile_colours():
    """Each render returns a new array; a visited tile's in-place recolouring shows."""
    env = gym.make("advrl/CarRacing-v0", renderer="fast")
    obs, _ = env.reset(seed=3)
    u = env.unwrapped
    r = FastRenderer()
    a, b = r.render(u), r.render(u)
    assert a is not b and not np.shares_memory(a, b) and np.array_equal(a, b)
    assert a.dtype == np.uint8 and a.shape == (96, 96, 3) and a.flags.c_contiguous
    for _ in range(60):  # past the zoom animation, on the first tiles
        env.step(np.array([0.0, 0.0, 0.0], dtype=np.float32))
    before = r.render(u)
    for _, color in u.road_poly:  # recolour every tile in place, as the contact listener does
        if isinstance(color, np.ndarray):
            color[:] = (200.0, 50.0, 50.0)
    after = r.render(u)
    assert np.abs(after.astype(int) - before.astype(int)).sum() > 1000
    ref = gym.make("advrl/CarRacing-v0", renderer="gymnasium").unwrapped
    ref.reset(seed=3)
    for _ in range(60):
        ref.step(np.array([0.0, 0.0, 0.0], dtype=np.float32))
    for _, color in ref.road_poly:
        if isinstance(color, np.ndarray):
            color[:] = (200.0, 50.0, 50.0)
    want = ref._render("state_pixels")
    assert np.abs(_gray(after) - _gray(want)).mean() <= MAX_MEAN_ABS


def test_new_track_after_reset_is_drawn():
    """The track cache follows a reset onto a new track."""
    fast = gym.make("advrl/CarRacing-v0", renderer="fast")
    ref = gym.make("advrl/CarRacing-v0", renderer="gymnasium")
    for seed in (5, 6):
        obs_f, _ = fast.reset(seed=seed)
        obs_r, _ = ref.reset(seed=seed)
        for _ in range(55):
            a = np.array([0.0, 0.3, 0.0], dtype=np.float32)
            obs_f, *_ = fast.step(a)
            obs_r, *_ = ref.step(a)
        assert np.abs(_gray(obs_f) - _gray(obs_r)).mean() <= MAX_MEAN_ABS


@pytest.mark.parametrize("reward", [-0.1, 0.0, 12.3, 999.6, -100.0, 12345.0])
def test_reward_digits_match(reward):
    """The reward text (rendered once per string) matches gymnasium's, wide texts included."""
    fast = gym.make("advrl/CarRacing-v0", renderer="fast").unwrapped
    ref = gym.make("advrl/CarRacing-v0", renderer="gymnasium").unwrapped
    fast.reset(seed=0)
    ref.reset(seed=0)
    fast.reward = ref.reward = reward
    got, want = FastRenderer().render(fast), ref._render("state_pixels")
    assert np.abs(got[84:, :24].astype(int) - want[84:, :24].astype(int)).max() <= 2
