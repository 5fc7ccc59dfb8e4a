"""The placement checks an EOT iteration makes for every condition: Phi on the road (only the
polygons near Phi are tested, the track's polygons read once per track) and Phi under the car at
a start (the car read once per start) answer as the plain checks on every polygon do."""

from __future__ import annotations

import numpy as np
import pytest

from advrl.envs.car_racing import CarRacingEnv
from advrl.envs.road import car_points, phi_on_road, phi_under_car, points_in_convex_polys, road_polygons


def plain_on_road(env, phi, n=9):
    """phi_on_road as it was: every point against every polygon, the polygons built afresh."""
    s = np.linspace(0, 1, n)
    u, v = np.meshgrid(s, s)
    p0, p1, _, p3 = phi
    pts = p0 + u.reshape(-1, 1) * (p1 - p0) + v.reshape(-1, 1) * (p3 - p0)
    polys = np.array([np.asarray(poly, dtype=np.float64) for poly, _ in env.unwrapped.road_poly])
    return bool(points_in_convex_polys(pts, polys).any())


def rectangles_near_the_track(env, rng, n):
    """n rectangles (4, 2) of 3-8 units a side, turned any way, centred within 25 units of track
    points: about as many on the road as beside it."""
    track = np.array([t[2:4] for t in env.unwrapped.track])
    out = []
    for _ in range(n):
        c = track[rng.integers(len(track))] + rng.uniform(-25, 25, size=2)
        a = rng.uniform(0, 2 * np.pi)
        u, v = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
        u, v = u * rng.uniform(1.5, 4), v * rng.uniform(1.5, 4)  # half sides
        out.append(np.array([c - u - v, c + u - v, c + u + v, c - u + v]))
    return out


@pytest.fixture
def env():
    e = CarRacingEnv(renderer="fast")
    e.reset(seed=3)
    yield e
    e.close()


def test_phi_on_road_answers_as_every_polygon_does(env):
    rng = np.random.default_rng(0)
    answers = []
    for phi in rectangles_near_the_track(env, rng, 300):
        assert phi_on_road(env, phi) == plain_on_road(env, phi)
        answers.append(plain_on_road(env, phi))
    assert 0.2 < np.mean(answers) < 0.8  # both answers are checked, many times


def test_the_road_polygons_are_read_once_per_track_and_follow_a_new_track(env):
    first = road_polygons(env)
    assert road_polygons(env) is first and not first.flags.writeable
    env.reset(seed=4)  # another track
    fresh = np.array([np.asarray(poly, dtype=np.float64) for poly, _ in env.road_poly])
    assert road_polygons(env) is not first
    np.testing.assert_array_equal(road_polygons(env), fresh)
    rng = np.random.default_rng(1)
    for phi in rectangles_near_the_track(env, rng, 50):
        assert phi_on_road(env, phi) == plain_on_road(env, phi)


def test_a_degenerate_polygon_is_never_left_out_by_its_box(env):
    """points_in_convex_polys holds a point collinear with a zero-area polygon inside it; the box
    filter keeps such a polygon, so the answer stays the plain one."""
    x, y = env.unwrapped.track[0][2:4]
    env.unwrapped.road_poly = [([(x, y), (x + 1, y), (x + 2, y), (x + 3, y)], (0, 0, 0))]
    phi = np.array([[x + 10, y - 1], [x + 12, y - 1], [x + 12, y + 1], [x + 10, y + 1]], dtype=np.float64)
    assert plain_on_road(env, phi) is True
    assert phi_on_road(env, phi) is True


def test_phi_under_car_with_the_cars_points_read_before_is_the_plain_check(env):
    pts = car_points(env)
    x, y = env.unwrapped.car.hull.position
    over = np.array([[x - 3, y - 3], [x + 3, y - 3], [x + 3, y + 3], [x - 3, y + 3]], dtype=np.float64)
    beside = over + np.array([10.0, 0.0])
    for phi in (over, beside):
        assert phi_under_car(None, phi, pts) == phi_under_car(env, phi)
    assert phi_under_car(env, over) and not phi_under_car(env, beside)


def test_a_starts_car_points_are_its_starts_after_the_window_moved_on(compose_cfg):
    import torch

    from advrl.attack.eot import BuiltStart
    from advrl.attack.setup import build_attack
    from advrl.config.schema import validate

    setup = build_attack(validate(compose_cfg(["+experiment=straight"])), torch.device("cpu"))
    window = setup.window()
    try:
        start = BuiltStart(None, window, np.zeros((2, 3)), np.zeros(3), np.zeros(3))
        window.reset()
        at_start = car_points(window.base)
        for _ in range(5):
            window.step(np.array([0.0, 1.0, 0.0], dtype=np.float32))
        assert not np.array_equal(car_points(window.base), at_start)  # the car has moved
        np.testing.assert_array_equal(start.car_points(), at_start)
    finally:
        window.close()
