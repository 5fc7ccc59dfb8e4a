"""The differentiable view renderer draws what gymnasium's renderer draws, at the same states.

gymnasium's own renderer (``renderer="gymnasium"``) drives a seed with tests/envs/driving.py's
script; after the zoom animation (t >= 1 s) frames are recorded with their `CarState` on the road
(the calm following) and on the grass (the spin and the braking that follow it), and the same
states are drawn by `ViewRenderer` on the track's rasterised `GroundMap` (its road in the colours
it had when the recording began, as a map made at a window's start has them: the car recolours
the tiles it visits, by up to 5 gray levels, which is most of what remains). The frames are compared
in gray levels (0.299 R + 0.587 G + 0.114 B, 0..255), the scene (rows 0..83) and the dashboard
(rows 84..95) apart. The reward digits are not a function of the state: each frame's are drawn
from its reward (`digits_block`).

The learned map (the attacker's) is made from one rollout's frames and judged on a second pass
over the same stretch at another speed (so at other poses), on the frames whose views it covers.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import pytest
import torch

import advrl  # noqa: F401  (registers advrl/CarRacing-v0)
from advrl.envs.ground_map import GroundMap, MapCoverageError, region_around
from advrl.envs.view_renderer import ViewRenderer, digits_block
from tests.envs.driving import follow_track, mixed_driving

GRAY = np.array([0.299, 0.587, 0.114])
SEED = 0
ROAD_STEPS = range(55, 260, 5)  # mixed_driving's "follow" phase, past the zoom animation
GRASS_STEPS = range(262, 380, 3)  # its "spin" onto the grass and its "brake" there
MAX_MEAN_ABS = 2.0  # gray levels, over the frames of a kind
MIN_WITHIN_16 = 0.97  # share of pixels within 16 gray levels
# the learned map: measured 0.39 gray levels and 99.9% within 16, on all 36 frames
LEARNED_MAX_MEAN_ABS = 0.8
LEARNED_MIN_WITHIN_16 = 0.995
LEARNED_MIN_FRAMES = 30  # of the second pass's 36 frames, the ones whose views it covers


def _gray(frames: np.ndarray) -> np.ndarray:
    return frames.astype(np.float64) @ GRAY


def _record(actions, steps: set, seed: int = SEED):
    """Drive gymnasium's renderer with ``actions(env)`` and record the frames of ``steps``:
    (env, frames (N, 96, 96, 3), states (N, 8), rewards (N,), on grass (N,) bool, the road
    polygons' colours at the first recorded step)."""
    env = gym.make("advrl/CarRacing-v0", renderer="gymnasium")
    env.reset(seed=seed)
    u = env.unwrapped
    next_action = actions(env)
    frames, states, rewards, grass = [], [], [], []
    colors = None
    for i in range(1, max(steps) + 1):
        if i not in steps:
            u.skip_next_render()  # nobody looks at it
        obs, _, term, trunc, _ = env.step(next_action())
        assert not (term or trunc), f"the episode ended at step {i}"
        if i in steps:
            if colors is None:  # the track as the window starting here finds it
                colors = [np.array(c, dtype=np.float64) for _, c in u.road_poly]
            frames.append(obs.copy())
            states.append(u.car_state().as_array())
            rewards.append(u.reward)
            grass.append(all(len(w.tiles) == 0 for w in u.car.wheels))
    return env, np.array(frames), np.array(states), np.array(rewards), np.array(grass), colors


def _diffs(renderer: ViewRenderer, frames, states, rewards) -> np.ndarray:
    """(N, 96, 96) |gray difference| between gymnasium's frames and the renderer's."""
    digits = torch.from_numpy(np.stack([digits_block(r) for r in rewards]))
    with torch.no_grad():
        got = renderer.frames(torch.from_numpy(states), digits=digits).numpy()
    return np.abs((got.astype(np.float64) + 1.0) * 128.0 - _gray(frames))


def _mixed(seed: int, every: int | None = None):
    """The recorded drive: ROAD_STEPS and GRASS_STEPS, or every ``every``-th step of their span."""
    script = {}

    def actions(env):
        script["it"] = mixed_driving(env, seed)
        return lambda: next(script["it"])

    steps = set(ROAD_STEPS) | set(GRASS_STEPS) if every is None else set(range(ROAD_STEPS[0], GRASS_STEPS[-1] + 1, every))
    return _record(actions, steps, seed)


@pytest.fixture(scope="module")
def drive():
    return _mixed(SEED)


def _check_rasterised(drive, seed: int) -> None:
    env, frames, states, rewards, grass, colors = drive
    assert grass.sum() >= 10 and (~grass).sum() >= 10, "the drive must give frames on the road and on the grass"
    t0 = time.perf_counter()
    # the road as it was when the recording began (the car recolours the tiles it visits)
    ground = GroundMap.rasterised(env, region_around(states), texels_per_unit=8, road_colors=colors)
    t1 = time.perf_counter()
    d = _diffs(ViewRenderer(ground), frames, states, rewards)
    print(f"\nseed {seed}: rasterised map {ground.shape} in {t1 - t0:.2f} s; {len(frames)} frames drawn in "
          f"{time.perf_counter() - t1:.2f} s")
    for kind, on in (("road", ~grass), ("grass", grass)):
        for part, rows in (("scene", slice(0, 84)), ("dashboard", slice(84, 96))):
            x = d[on, rows]
            mean, within = x.mean(), (x <= 16).mean()
            print(f"{kind:5s} {part:9s} ({on.sum()} frames): mean |diff| {mean:.3f}, within 16: {100 * within:.2f}%, "
                  f"worst frame {x.mean(axis=(1, 2)).max():.2f}")
            assert mean <= MAX_MEAN_ABS, (seed, kind, part, mean)
            assert within >= MIN_WITHIN_16, (seed, kind, part, within)


def test_parity_on_rasterised_map(drive):
    _check_rasterised(drive, SEED)


@pytest.mark.slow
def test_parity_on_rasterised_map_every_frame_five_seeds():
    """Every frame of the drive's span (326 a seed), five seeds."""
    for seed in range(5):
        _check_rasterised(_mixed(seed, every=1), seed)


@pytest.mark.slow  # the learned map itself is tested in test_ground_map.py; its parity in the full run
def test_parity_on_learned_map():
    first = _record(lambda env: lambda: follow_track(env, 35.0), set(range(50, 300, 2)))
    second = _record(lambda env: lambda: follow_track(env, 28.0), set(range(80, 260, 5)))
    _, frames1, states1, _, _, _ = first
    env2, frames2, states2, rewards2, _, colors2 = second
    ground = GroundMap.learned(frames1, states1, region_around(np.concatenate([states1, states2])), 8)
    renderer = ViewRenderer(ground)
    covered = []
    for b in range(len(states2)):
        try:
            renderer.check_coverage(torch.from_numpy(states2[b:b + 1]))
            covered.append(b)
        except MapCoverageError:
            pass
    covered = np.array(covered, dtype=int)
    assert len(covered) >= LEARNED_MIN_FRAMES, f"only {len(covered)} of {len(states2)} views covered"
    d = _diffs(renderer, frames2[covered], states2[covered], rewards2[covered])
    raster = _diffs(ViewRenderer(GroundMap.rasterised(env2, ground.region, 8, road_colors=colors2)),
                    frames2[covered], states2[covered], rewards2[covered])
    for name, x in (("learned", d), ("rasterised", raster)):
        sc, da = x[:, :84], x[:, 84:]
        print(f"\n{name} map, second pass ({len(covered)} of {len(states2)} frames): scene mean |diff| "
              f"{sc.mean():.3f}, within 16: {100 * (sc <= 16).mean():.2f}%; dashboard {da.mean():.3f}, "
              f"{100 * (da <= 16).mean():.2f}%")
    assert d[:, :84].mean() <= LEARNED_MAX_MEAN_ABS
    assert (d[:, :84] <= 16).mean() >= LEARNED_MIN_WITHIN_16
