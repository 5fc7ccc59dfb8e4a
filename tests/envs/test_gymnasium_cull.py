"""gymnasium's renderer with the ground polygons it would skip left out before its own test
(`CarRacingEnv.cull_ground`) draws exactly gymnasium's pixels: every judged, physical frame stands
on this."""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from advrl.envs.car_racing import CarRacingEnv, maybe_visible  # noqa: E402
from tests.envs.test_ground_patch import _phi_beside_road, _random_patch  # noqa: E402


def _both(env, mode):
    env.cull_ground = True
    culled = env._render(mode)
    env.cull_ground = False
    own = env._render(mode)
    env.cull_ground = True
    return culled, own


@pytest.mark.parametrize("seed,randomize", [(3, False), (11, False), (5, True)])
def test_culled_ground_is_gymnasiums_own_drawing(seed, randomize):
    env = CarRacingEnv(renderer="gymnasium", domain_randomize=randomize)
    env.reset(seed=seed)
    env.set_ground_patch(_random_patch(seed), _phi_beside_road(env.track, 10))
    frames = 0
    for k in range(160):  # the zoom-in of the first second, turns, tiles recoloured as they are visited
        env.step(np.array([0.6 * np.sin(k / 12), 0.35, 0.0]))
        if k % 4 == 0 or k < 50 and k % 2 == 0:
            for mode in ("state_pixels", "rgb_array"):
                culled, own = _both(env, mode)
                np.testing.assert_array_equal(culled, own)
            frames += 1
    assert frames > 40
    env.close()


def test_maybe_visible_keeps_what_gymnasiums_test_draws():
    # squares across and around the window, at a rotation and a zoom: every square gymnasium's own
    # test would draw (a vertex within its grown window) is kept
    from gymnasium.envs.box2d import car_racing as G

    rng = np.random.default_rng(0)
    centres = rng.uniform(-400, 400, (2000, 2))
    squares = centres[:, None, :] + np.array([[0, 0], [6, 0], [6, 6], [0, 6]], dtype=np.float64)[None]
    zoom, translation, angle = 2.7, (500.0, 200.0), 0.7
    keep = maybe_visible(squares, zoom, translation, angle)
    c, s = np.cos(angle), np.sin(angle)
    for sq, k in zip(squares, keep, strict=True):
        pts = [((x * c - y * s) * zoom + translation[0], (x * s + y * c) * zoom + translation[1]) for x, y in sq]
        drawn = any(-G.MAX_SHAPE_DIM <= px <= G.WINDOW_W + G.MAX_SHAPE_DIM
                    and -G.MAX_SHAPE_DIM <= py <= G.WINDOW_H + G.MAX_SHAPE_DIM for px, py in pts)
        assert k or not drawn
    assert 0 < keep.sum() < len(keep)  # and it does leave some out
