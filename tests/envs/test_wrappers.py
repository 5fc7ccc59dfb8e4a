"""The agent's view: paper grayscale, 4 distinct frames, one action repeat, car state."""

from __future__ import annotations

import numpy as np
import pytest

from advrl.envs.wrappers import make_agent_env
from advrl.geometry.gray import GRAY_HI, GRAY_LO, gray_to_uint8, rgb_to_gray, uint8_to_gray


def test_gray_matches_paper_normalisation():
    rgb = np.array([[[0, 0, 0], [255, 255, 255], [102, 204, 102], [102, 102, 102]]], dtype=np.uint8)
    g = rgb_to_gray(rgb)
    expected = (rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])) / 128 - 1
    np.testing.assert_allclose(g, expected, atol=1e-5)
    assert g.dtype == np.float32
    assert g.min() >= GRAY_LO and g.max() <= GRAY_HI + 1e-6
    np.testing.assert_allclose(uint8_to_gray(gray_to_uint8(g)), g, atol=0.5 / 128 + 1e-6)


@pytest.mark.parametrize("repeat", [1, 2, 3])
def test_stack_holds_distinct_decisions_and_repeat_counts_frames(repeat):
    env = make_agent_env(repeat, renderer="gymnasium")
    obs, info = env.reset(seed=1)
    assert obs.shape == (4, 96, 96) and obs.dtype == np.float32
    # At reset the stack is the reset frame, padded.
    assert all(np.array_equal(obs[0], obs[i]) for i in range(4))
    t0 = info["car_state"].t
    frames = []
    for _ in range(60):  # past the zoom animation, so frames differ while moving
        obs, r, term, trunc, info = env.step(np.array([0.0, 1.0, 0.0], dtype=np.float32))
        frames.append(obs[-1].copy())
        assert info["frames"] == repeat
    assert info["car_state"].t == pytest.approx(t0 + 60 * repeat / 50.0)
    # The newest 4 stack entries are the last 4 decisions' frames, in order, all distinct.
    for k in range(4):
        np.testing.assert_array_equal(obs[k], frames[-4 + k])
    assert not np.array_equal(obs[-1], obs[-2])
    env.close()


def test_action_repeat_equals_manual_stepping():
    """Repeat k with skipped renders gives the same last frame and summed reward as k plain steps."""
    import gymnasium as gym

    from advrl.envs import ENV_ID

    env = make_agent_env(3, renderer="gymnasium", frame_stack=1)
    raw = gym.make(ENV_ID, renderer="gymnasium")
    env.reset(seed=5)
    raw.reset(seed=5)
    a = np.array([0.3, 0.8, 0.0], dtype=np.float32)
    for _ in range(10):
        obs, r, *_ = env.step(a)
        total = 0.0
        for _ in range(3):
            raw_obs, rr, *_ = raw.step(a)
            total += rr
        np.testing.assert_allclose(obs[-1], rgb_to_gray(raw_obs), atol=1e-6)
        assert r == pytest.approx(total)


@pytest.mark.parametrize("bad", [0, -1, 1.5, "2", True])
def test_bad_action_repeat_is_rejected_at_construction(bad):
    with pytest.raises(ValueError, match="action_repeat"):
        make_agent_env(bad, renderer="gymnasium")


def test_unknown_renderer_and_bad_seed_are_named():
    with pytest.raises(ValueError, match="renderer='pixar'"):
        make_agent_env(2, renderer="pixar")
    env = make_agent_env(2, renderer="gymnasium")
    with pytest.raises(TypeError, match="seed='7'"):
        env.reset(seed="7")
    with pytest.raises(TypeError, match="seed=1.5"):
        env.reset(seed=1.5)


@pytest.mark.filterwarnings("ignore:.*is different from the unwrapped version")  # checking the stack is the point
def test_the_agent_env_passes_gymnasiums_checker_and_rebuilds_from_its_spec():
    """check_env on the whole wrapper stack, and gym.make(env.spec) rebuilds the same stack: the
    same observations for the same seed and actions (every wrapper records its arguments)."""
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    env = make_agent_env(2, frame_stack=3)
    check_env(env, skip_render_check=True)
    again = gym.make(env.spec)
    assert [w.name for w in again.spec.additional_wrappers] == [w.name for w in env.spec.additional_wrappers]
    o1, _ = env.reset(seed=3)
    o2, _ = again.reset(seed=3)
    assert o1.shape == (3, 96, 96) and np.array_equal(o1, o2)
    for _ in range(6):
        a = np.array([0.2, 0.6, 0.0], np.float32)
        assert np.array_equal(env.step(a)[0], again.step(a)[0])
    assert again.get_wrapper_attr("repeat") == 2
    env.close()
    again.close()


def test_the_ground_patch_wrapper_rebuilds_from_its_spec_around_gymnasiums_own_env():
    import gymnasium as gym

    from advrl.envs.wrappers import GroundPatch

    phi = np.array([[10.0, 60.0], [20.0, 60.0], [20.0, 50.0], [10.0, 50.0]])
    patch = np.linspace(-0.9, 0.9, 30).reshape(5, 6)
    env = GroundPatch(gym.make("CarRacing-v3"), patch, phi)
    again = gym.make(env.spec)
    assert isinstance(again, GroundPatch)
    np.testing.assert_array_equal(again.ground_patch.phi, phi)
    o1, _ = env.reset(seed=1)
    o2, _ = again.reset(seed=1)
    assert np.array_equal(o1, o2)
    env.close()
    again.close()
