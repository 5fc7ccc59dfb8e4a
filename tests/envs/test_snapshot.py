"""Snapshots: a restored rollout follows the replayed one (reset + same actions) to < 1e-3."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from advrl.envs import ENV_ID

RENDERER = "fast"  # physics does not depend on it


def follow_track(env, rng, chaos: bool) -> np.ndarray:
    """Steer at a waypoint ~6 tiles ahead (on-road driving); `chaos` adds random swerves."""
    car = env.car_state()
    track = env.track
    d = [(x - car.x) ** 2 + (y - car.y) ** 2 for _, _, x, y in track]
    i = (int(np.argmin(d)) + 6) % len(track)
    tx, ty = track[i][2], track[i][3]
    want = math.atan2(-(tx - car.x), ty - car.y)  # Box2D heading: 0 faces +y
    err = (want - car.heading + math.pi) % (2 * math.pi) - math.pi
    steer = float(np.clip(-2.0 * err, -1, 1))
    gas = 0.5 if car.speed < 45 else 0.0
    if chaos:
        steer = float(rng.uniform(-1, 1))
        gas = float(rng.uniform(0, 1))
    return np.array([steer, gas, 0.0], dtype=np.float32)


def drive(env, n, seed, start=0):
    """n deterministic actions: on-road driving with bursts of swerving off the road."""
    rng = np.random.default_rng(seed)
    acts, poses = [], []
    for k in range(start, start + n):
        a = follow_track(env, rng, chaos=(k // 30) % 3 == 2)
        env.step(a)
        acts.append(a)
        poses.append(env.car_state().as_array())
    return np.array(acts), np.array(poses)


def replay(env, acts):
    out = []
    for a in acts:
        _, r, *_ = env.step(a)
        out.append(np.r_[env.car_state().as_array(), r, env.tile_visited_count])
    return np.array(out)


@pytest.mark.parametrize("seed", [3, 11])
def test_restored_rollout_matches_replayed_rollout(seed):
    env = gym.make(ENV_ID, renderer=RENDERER).unwrapped
    env.reset(seed=seed)
    burn_in, _ = drive(env, 70, seed)
    snap = env.snapshot()
    window, _ = drive(env, 100, seed + 1, start=70)

    # Reference: reset + replay of the burn-in, then the window (what the attack did before).
    ref_env = gym.make(ENV_ID, renderer=RENDERER).unwrapped
    ref_env.reset(seed=seed)
    replay(ref_env, burn_in)
    ref = replay(ref_env, window)

    for other_track_first in (False, True):
        if other_track_first:  # restore must also work after the env moved to another track
            env.reset(seed=seed + 1000)
        frame = env.restore(snap)
        assert frame is not None and frame.shape == (96, 96, 3)
        got = replay(env, window)
        pos_err = np.abs(got[:, :2] - ref[:, :2]).max()
        assert pos_err < 1e-3, pos_err
        assert np.abs(got[:, 2] - ref[:, 2]).max() < 1e-3  # heading
        np.testing.assert_allclose(got[:, 8], ref[:, 8], atol=1e-4)  # rewards
        np.testing.assert_array_equal(got[:, 9], ref[:, 9])  # tiles visited
    assert ref[-1, 9] > ref[0, 9], "the window should visit new tiles (on-road driving)"


def test_restore_brings_back_the_frame_and_counters():
    env = gym.make(ENV_ID, renderer=RENDERER).unwrapped
    env.reset(seed=4)
    drive(env, 40, 4)
    snap = env.snapshot()
    state, reward, t = env.state.copy(), env.reward, env.t
    drive(env, 30, 5)
    frame = env.restore(snap)
    np.testing.assert_array_equal(frame, state)
    assert env.reward == reward and env.t == t
    # And the next rendered frame equals the one the original produced.
    a = np.array([0.1, 0.5, 0.0], dtype=np.float32)
    env2 = gym.make(ENV_ID, renderer=RENDERER).unwrapped
    env2.reset(seed=4)
    drive(env2, 40, 4)
    o_ref, *_ = env2.step(a)
    o_got, *_ = env.step(a)
    assert np.abs(o_got.astype(int) - o_ref.astype(int)).max() <= 1


def test_snapshot_before_reset_is_an_error():
    env = gym.make(ENV_ID, renderer=RENDERER).unwrapped
    with pytest.raises(RuntimeError, match="reset"):
        env.snapshot()


def test_restore_onto_another_track_redraws_the_snapshot_track():
    """After a reset to another track, restore rebuilds the tiles and what is drawn of them."""
    env = gym.make(ENV_ID, renderer=RENDERER).unwrapped
    env.reset(seed=21)
    drive(env, 30, 21)
    snap = env.snapshot()
    a = np.array([0.0, 0.4, 0.0], dtype=np.float32)
    ref, *_ = env.step(a)
    env.reset(seed=22)
    env.restore(snap)
    got, *_ = env.step(a)
    assert np.abs(got.astype(int) - ref.astype(int)).max() <= 1
