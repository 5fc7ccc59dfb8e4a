"""GroundMap: the track rasterised top-down, the attacker's map learned from frames, the patch."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from advrl.envs.car_racing import CarRacingEnv
from advrl.envs.ground_map import GroundMap, MapCoverageError, region_around
from advrl.envs.view_renderer import ViewRenderer
from advrl.geometry.gray import GRAY_WEIGHTS
from advrl.geometry.patch import drawn_patch
from advrl.geometry.view import box_blur


def _luma_gray(rgb) -> float:
    """A colour as the map holds it: gymnasium's int() of each channel, less smoothscale's 2."""
    return float(np.dot([max(int(c) - 2, 0) for c in rgb], GRAY_WEIGHTS)) / 128.0 - 1.0


@pytest.fixture(scope="module")
def env():
    e = CarRacingEnv(renderer="fast")
    e.reset(seed=0)
    yield e
    e.close()


def _track_states(env, first: int, last: int, t: float = 2.0) -> np.ndarray:
    """(N, 8) CarState rows sitting on the track's points first..last-1, facing along it
    (gymnasium starts the car at track[0] with its angle beta), at rest."""
    rows = []
    for _, beta, x, y in env.track[first:last]:
        rows.append([x, y, beta, 0.0, 0.0, 0.0, 0.0, t])
    return np.array(rows)


def _value_at(ground: GroundMap, x: float, y: float) -> float:
    col = int((x - ground.origin[0]) * ground.texels_per_unit)
    row = int((y - ground.origin[1]) * ground.texels_per_unit)
    return float(ground.texture.detach()[row, col])


def test_region_around_and_bad_region(env):
    box = region_around(np.array([[0.0, 1.0, 5.0], [10.0, -4.0, 0.0]]), reach=5.0)
    assert box == (-5.0, -9.0, 15.0, 6.0)
    with pytest.raises(ValueError, match=r"region must be a finite world box .* got \(0, 0, -1, 5\)"):
        GroundMap.rasterised(env, (0, 0, -1, 5))
    with pytest.raises(ValueError, match="texels_per_unit=0 must be a positive number"):
        GroundMap.rasterised(env, (0, 0, 10, 10), texels_per_unit=0)


def test_rasterised_has_gymnasium_colours(env):
    x, y = env.car.hull.position
    ground = GroundMap.rasterised(env, (x - 60, y - 60, x + 60, y + 60), texels_per_unit=8)
    assert ground.shape == (960, 960) and ground.texture.dtype == torch.float32 and ground.full
    tiles = [(poly, color) for poly, color in env.road_poly if isinstance(color, np.ndarray)]
    checked = 0
    for poly, color in tiles:
        cx, cy = np.mean(poly, axis=0)
        if abs(cx - x) < 50 and abs(cy - y) < 50:
            assert _value_at(ground, cx, cy) == pytest.approx(_luma_gray(color), abs=1e-5)
            checked += 1
    assert checked >= 10
    # a grass square's centre (a fifth of the dimension away from any road polygon) and a point of
    # the background between squares
    road = np.array([p for poly, _ in env.road_poly for p in poly])
    d = 1000.0 / 60.0  # GRASS_DIM
    found = {"grass": 0, "bg": 0}
    for i in range(-20, 20, 2):
        for j in range(-20, 20, 2):
            for kind, (px, py) in (("grass", (d * i + d / 2, d * j + d / 2)), ("bg", (d * i + 1.5 * d, d * j + d / 2))):
                if abs(px - x) < 50 and abs(py - y) < 50 and np.hypot(*(road - (px, py)).T).min() > 12:
                    want = _luma_gray(env.grass_color if kind == "grass" else env.bg_color)
                    assert _value_at(ground, px, py) == pytest.approx(want, abs=1e-5), kind
                    found[kind] += 1
    assert found["grass"] and found["bg"], found


def test_learned_map_recovers_the_ground_and_leaves_out_car_and_dashboard(env):
    states = _track_states(env, 2, 14)
    region = region_around(states)
    truth = GroundMap.rasterised(env, region, texels_per_unit=8)
    frames = ViewRenderer(truth).frames(torch.from_numpy(states)).detach()
    learned = GroundMap.learned(frames, states, region, texels_per_unit=8)
    assert learned.shape == truth.shape
    cov = learned.coverage
    assert 0.1 < cov.float().mean() < 0.9  # seen around the track points, not in the region's corners
    assert not cov[0, 0] and not cov[-1, -1]
    # the learned ground is the true one blurred by about a state pixel
    blurred = box_blur(truth.texture, 0.6 * 8)
    err = (learned.texture - blurred).abs()[cov]
    assert err.mean() < 0.03, err.mean()
    # no car (its hull is darker than anything on the ground, its wheels black) and no dashboard
    # (its bars) in it: the covered texels stay in the ground's range
    lo, hi = float(truth.texture.min()), float(truth.texture.max())
    assert learned.texture[cov].min() >= lo - 0.05 and learned.texture[cov].max() <= hi + 0.05


def test_learned_leaves_out_zoom_frames_and_checks_shapes(env):
    states = _track_states(env, 2, 4)
    region = region_around(states)
    frames = np.zeros((2, 96, 96), dtype=np.float32)
    states[:, 7] = 0.5  # in the zoom animation: not ground at full zoom
    assert not GroundMap.learned(frames, states, region).coverage.any()
    with pytest.raises(ValueError, match=r"frames must be \(N, 96, 96\) gray .* got shape \(2, 64, 64\)"):
        GroundMap.learned(np.zeros((2, 64, 64)), states, region)
    with pytest.raises(ValueError, match=r"states must be \(N, 8\) CarState rows, one per frame \(2\); got shape \(3, 8\)"):
        GroundMap.learned(frames, np.zeros((3, 8)), region)


def _phi(cx: float, cy: float, half: float = 2.0) -> np.ndarray:
    return np.array([[cx - half, cy + half], [cx + half, cy + half], [cx + half, cy - half], [cx - half, cy - half]])


def test_with_patch_paints_drawn_cells_differentiably(env):
    x, y = env.car.hull.position
    ground = GroundMap.rasterised(env, (x - 30, y - 30, x + 30, y + 30), texels_per_unit=8)
    patch = torch.tensor([[-0.6, 0.1], [0.5, 0.9]], requires_grad=True)
    phi = _phi(x + 10, y + 5)  # corners TL, TR, BR, BL: columns run along +x, rows along -y
    painted = ground.with_patch(patch, phi)
    assert painted.texture is not ground.texture and ground.texture.grad_fn is None
    drawn = drawn_patch(patch.detach())
    for (r, c), (dx, dy) in {(0, 0): (-1, 1), (0, 1): (1, 1), (1, 0): (-1, -1), (1, 1): (1, -1)}.items():
        assert _value_at(painted, x + 10 + dx, y + 5 + dy) == pytest.approx(float(drawn[r, c]), abs=1e-6)
    assert _value_at(painted, x + 10, y + 10) == _value_at(ground, x + 10, y + 10)  # beyond it: the ground
    painted.texture.sum().backward()
    # each cell's gradient: the texels it covers (2 x 2 units at 8 per unit, grown by gymnasium's fill)
    assert torch.all(patch.grad > 0.9 * 16 * 16) and torch.all(patch.grad < 1.2 * 16 * 16)


def test_with_patch_refuses_phi_off_the_map(env):
    x, y = env.car.hull.position
    ground = GroundMap.rasterised(env, (x - 20, y - 20, x + 20, y + 20), texels_per_unit=4)
    with pytest.raises(MapCoverageError) as err:
        ground.with_patch(torch.zeros(2, 2), _phi(x + 19, y))
    msg = str(err.value)
    assert "\n" not in msg and "does not cover Phi" in msg and "widen the map's region" in msg
    assert f"x in [{x + 17:.1f}, {x + 21:.1f}]" in msg
    with pytest.raises(ValueError, match=r"phi must be 4 finite world corners \(4, 2\); got shape \(3, 2\)"):
        ground.with_patch(torch.zeros(2, 2), np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"patch must be a 2-D gray image \(h, w\); got shape \(2, 2, 2\)"):
        ground.with_patch(torch.zeros(2, 2, 2), _phi(x, y))


def test_learned_map_extends_its_edges(env):
    """Uncovered texels next to seen ground continue it (a little), then the mean."""
    from advrl.envs.ground_map import _extend

    texture = torch.zeros(10, 10)
    covered = torch.zeros(10, 10, dtype=torch.bool)
    texture[:, :3] = torch.tensor([0.2, 0.4, 0.6])
    covered[:, :3] = True
    out = _extend(texture, covered, 2)
    torch.testing.assert_close(out[:, :3], texture[:, :3])
    torch.testing.assert_close(out[:, 3:5], torch.full((10, 2), 0.6))  # the edge's value, two texels on
    assert math.isclose(float(out[0, 9]), 0.4, abs_tol=1e-6)  # the rest: the mean of the covered texels
