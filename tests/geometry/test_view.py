"""advrl.geometry.view: the ground sampled through psi, cells painted on a texture, soft bars."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from advrl.geometry.camera import pixel_to_world, world_to_pixel
from advrl.geometry.view import (
    GroundSampler,
    box_blur,
    cell_cover,
    cells_coverage,
    interval_coverage,
    inverse_bilinear,
    over,
    paint_cells,
    pixel_to_world_matrix,
    sample_ground,
    soft_bars,
)

TPU = 4.0  # texels per world unit in these tests


def _w2t(x0: float, y0: float, tpu: float = TPU, dtype=torch.float64) -> torch.Tensor:
    return torch.tensor([[tpu, 0, -tpu * x0], [0, tpu, -tpu * y0], [0, 0, 1]], dtype=dtype)


def test_pixel_to_world_matrix_is_psi_inverse():
    pose = torch.tensor([[3.0, -7.0, 0.4], [-20.0, 11.0, -2.9]], dtype=torch.float64)
    pixels = torch.rand(2, 50, 2, dtype=torch.float64) * 96
    m = pixel_to_world_matrix(pose)
    got = pixels @ m[:, :2, :2].transpose(1, 2) + m[:, None, :2, 2]
    torch.testing.assert_close(got, pixel_to_world(pixels, pose))
    torch.testing.assert_close(world_to_pixel(got, pose), pixels)


@pytest.mark.parametrize("supersample", [1, 2, 4])
def test_constant_texture_renders_constant(supersample):
    texture = torch.full((200, 300), 0.37)
    pose = torch.tensor([[10.0, 5.0, 0.3], [15.0, 0.0, -1.2]])
    out = sample_ground(texture, _w2t(-30.0, -20.0, TPU, torch.float32), pose, supersample=supersample)
    assert out.shape == (2, 1, 84, 96)
    torch.testing.assert_close(out, torch.full_like(out, 0.37))


def test_sample_ground_reads_the_texel_under_each_pixel():
    """A texture that is a linear function of the world reads, at each pixel, that function at
    the pixel's centre (area means of a linear function are its centre value)."""
    x0, y0, tpu = -60.0, -60.0, 8.0
    rows, cols = 960, 960
    cx = x0 + (torch.arange(cols, dtype=torch.float64) + 0.5) / tpu
    cy = y0 + (torch.arange(rows, dtype=torch.float64) + 0.5) / tpu
    texture = (0.01 * cx[None, :] - 0.02 * cy[:, None])[None]  # (1, H, W): f(x, y) = 0.01 x - 0.02 y
    pose = torch.tensor([[1.0, -2.0, 0.7]], dtype=torch.float64)
    out = sample_ground(texture, _w2t(x0, y0, tpu), pose, supersample=2)[0, 0]
    jj, ii = torch.meshgrid(torch.arange(84.0), torch.arange(96.0), indexing="ij")
    centres = torch.stack([ii + 0.5, jj + 0.5], -1).reshape(-1, 2).to(torch.float64)
    world = pixel_to_world(centres, pose)[0]
    want = (0.01 * world[:, 0] - 0.02 * world[:, 1]).reshape(84, 96)
    torch.testing.assert_close(out, want, atol=1e-9, rtol=0)


def test_batch_rows_do_not_depend_on_the_batch():
    torch.manual_seed(0)
    texture = torch.rand(2, 400, 400)
    poses = torch.tensor([[5.0, 5.0, 0.1], [-3.0, 8.0, 2.0], [0.0, 0.0, -0.5]])
    w2t = _w2t(-50.0, -50.0, TPU, torch.float32)
    three = sample_ground(texture, w2t, poses, supersample=2)
    assert three.shape == (3, 2, 84, 96)
    for b in range(3):
        torch.testing.assert_close(sample_ground(texture, w2t, poses[b:b + 1], supersample=2)[0], three[b])


def test_gradcheck_pose_and_cells():
    """float64 gradient checks on a tiny case: the pose through the sampling grid, the patch's
    cell values through `paint_cells` (a fixed weighting of the pixels makes it one output)."""
    torch.manual_seed(1)
    x0, y0 = -40.0, 25.0  # the texture spans x in [-40, 5], y in [25, 40]: the pixels below see it
    # a smooth random texture (bilinear sampling of it is what is differentiated)
    texture = box_blur(torch.rand(60, 180, dtype=torch.float64), 5.0)
    w2t = _w2t(x0, y0)
    size = (6, 10)  # the state's top-left 6 x 10 pixels: world x in [-33, -22], y in [31, 39]
    weights = torch.rand(1, 1, *size, dtype=torch.float64)

    def by_pose(pose):
        return (sample_ground(texture, w2t, pose, supersample=2, size=size) * weights).sum()

    pose = torch.tensor([[0.3, -0.2, 0.05]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(by_pose, (pose,), eps=1e-6, atol=1e-5)
    (grad,) = torch.autograd.grad(by_pose(pose), pose)
    assert (grad.abs() > 1e-4).all()  # every pose coordinate moves the pixels

    probe = pixel_to_world(torch.tensor([[5.0, 3.0]], dtype=torch.float64), pose.detach())[0, 0]
    phi = (probe + torch.tensor([[-2.0, 2.0], [2.0, 2.0], [2.0, -2.0], [-2.0, -2.0]], dtype=torch.float64)).numpy()
    texel, cell, weight = cell_cover(phi, (3, 4), w2t, texture.shape, subsamples=2)
    assert len(texel) > 0

    def by_cells(values):
        painted = paint_cells(texture, texel, cell, weight, values)
        return (sample_ground(painted, w2t, pose.detach(), supersample=2, size=size) * weights).sum()

    values = torch.rand(3, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(by_cells, (values,), eps=1e-6, atol=1e-5)


def test_patch_shows_where_world_to_pixel_puts_it():
    """Cells painted on a uniform texture: the pixels whose centre lies well inside a cell show
    that cell's value, those well outside the patch the ground's."""
    x0, y0, tpu = -60.0, -60.0, 8.0
    texture = torch.full((960, 960), -0.5, dtype=torch.float64)
    w2t = _w2t(x0, y0, tpu)
    pose = torch.tensor([[2.0, 1.0, 0.6]], dtype=torch.float64)
    # Phi: a rotated 8 x 6 rectangle about 15 units ahead of the car
    centre = pixel_to_world(torch.tensor([[48.0, 40.0]], dtype=torch.float64), pose)[0, 0].numpy()
    a = 0.35
    ex, ey = np.array([math.cos(a), math.sin(a)]) * 4.0, np.array([-math.sin(a), math.cos(a)]) * 3.0
    phi = np.stack([centre - ex + ey, centre + ex + ey, centre + ex - ey, centre - ex - ey])
    h, w = 3, 4
    values = torch.linspace(0.1, 0.9, h * w, dtype=torch.float64).reshape(h, w)
    texel, cell, weight = cell_cover(phi, (h, w), w2t, texture.shape, subsamples=2)
    out = sample_ground(paint_cells(texture, texel, cell, weight, values), w2t, pose, supersample=4)[0, 0]
    jj, ii = torch.meshgrid(torch.arange(84.0), torch.arange(96.0), indexing="ij")
    centres = torch.stack([ii + 0.5, jj + 0.5], -1).reshape(-1, 2).to(torch.float64)
    ab = inverse_bilinear(phi, pixel_to_world(centres, pose)[0].numpy())  # patch coordinates per pixel
    # a pixel's footprint is ~0.64 x 0.51 units: 0.45 units keeps it inside a cell (2 x 2 units)
    ma, mb = 0.45 / 8.0 * w, 0.45 / 6.0 * h
    ca, cb = ab[:, 0] * w, ab[:, 1] * h
    deep = ((ca % 1 > ma) & (ca % 1 < 1 - ma) & (cb % 1 > mb) & (cb % 1 < 1 - mb)
            & (ab[:, 0] > 0) & (ab[:, 0] < 1) & (ab[:, 1] > 0) & (ab[:, 1] < 1))
    far = (ab[:, 0] < -0.2) | (ab[:, 0] > 1.2) | (ab[:, 1] < -0.2) | (ab[:, 1] > 1.2)
    assert deep.sum() > 30 and far.sum() > 5000
    flat = out.reshape(-1)
    want = values.reshape(-1)[torch.from_numpy(np.floor(cb[deep]).astype(int) * w + np.floor(ca[deep]).astype(int))]
    torch.testing.assert_close(flat[torch.from_numpy(deep)], want, atol=1e-9, rtol=0)
    torch.testing.assert_close(flat[torch.from_numpy(far)], torch.full((int(far.sum()),), -0.5, dtype=torch.float64))


def test_cell_cover_grows_cells_as_gymnasium_draws_them():
    """Grown cells keep their size from the grown corner 0; the outline grows on every side."""
    phi = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]])  # 4 x 4 units, 2 x 2 cells
    w2t = _w2t(-5.0, -5.0, 8.0)
    plain = cell_cover(phi, (2, 2), w2t, (80, 80), grow=0.0, subsamples=1)
    grown = cell_cover(phi, (2, 2), w2t, (80, 80), grow=0.25, subsamples=1)
    assert len(plain[0]) == 32 * 32  # exactly the texels whose centre is inside
    assert len(grown[0]) == 36 * 36  # 2 texels more on each side
    counts = torch.bincount(grown[1], minlength=4)
    # cells are 16 texels long; the last row and column of cells take the 4 extra texels
    assert counts.tolist() == [16 * 16, 16 * 20, 20 * 16, 20 * 20]


def test_inverse_bilinear_round_trip():
    quad = np.array([[0.0, 0.0], [5.0, 1.0], [6.0, 5.0], [-1.0, 4.0]])
    ab = np.random.default_rng(0).uniform(-0.2, 1.2, size=(200, 2))
    a, b = ab[:, :1], ab[:, 1:]
    pts = (1 - a) * (1 - b) * quad[0] + a * (1 - b) * quad[1] + a * b * quad[2] + (1 - a) * b * quad[3]
    np.testing.assert_allclose(inverse_bilinear(quad, pts), ab, atol=1e-9)


def test_unsoftened_bars_cover_the_rectangles_area():
    edges_x = torch.arange(97, dtype=torch.float64) * (1000 / 96)  # window pixels per state column
    edges_y = 700 + torch.arange(13, dtype=torch.float64) * (100 / 12)
    boxes = torch.tensor([[[125.0, 151.0, 713.3, 781.0], [480.2, 501.0, 720.0, 761.0]]], dtype=torch.float64)
    cover = soft_bars(boxes, edges_x, edges_y)
    assert cover.shape == (1, 2, 12, 96)
    pixel_area = (1000 / 96) * (100 / 12)
    areas = (boxes[..., 1] - boxes[..., 0]) * (boxes[..., 3] - boxes[..., 2])
    torch.testing.assert_close(cover.sum((-1, -2)) * pixel_area, areas)
    assert cover.max() <= 1.0 and cover.min() >= 0.0
    # softened: the same area (the ramps are centred on the ends), spread over more pixels
    soft = soft_bars(boxes, edges_x, edges_y, softness=12.0)
    torch.testing.assert_close(soft.sum((-1, -2)) * pixel_area, areas)
    assert (soft > 0).sum() > (cover > 0).sum()


def test_interval_coverage_gradient_and_empty():
    edges = torch.arange(6, dtype=torch.float64)
    hi = torch.tensor(3.4, dtype=torch.float64, requires_grad=True)
    cov = interval_coverage(torch.tensor(0.5, dtype=torch.float64), hi, edges)
    torch.testing.assert_close(cov, torch.tensor([0.5, 1.0, 1.0, 0.4, 0.0], dtype=torch.float64))
    cov.sum().backward()
    assert hi.grad == 1.0  # one cell's share moves with the end
    empty = interval_coverage(torch.tensor(3.0), torch.tensor(2.0), edges.float())
    assert empty.sum() == 0
    soft = interval_coverage(torch.tensor(0.5), torch.tensor(3.4), edges.float(), softness=1.0)
    torch.testing.assert_close(soft.sum(), torch.tensor(2.9))


def test_over_and_box_blur():
    scene, layer, alpha = torch.tensor([0.2]), torch.tensor([0.8]), torch.tensor([0.25])
    torch.testing.assert_close(over(scene, layer, alpha), torch.tensor([0.35]))
    torch.testing.assert_close(over(scene, alpha * layer, alpha, premultiplied=True), torch.tensor([0.35]))
    x = torch.zeros(21, 21)
    x[10, 10] = 1.0
    y = box_blur(x, 3.5)
    torch.testing.assert_close(y.sum(), torch.tensor(1.0))
    assert (y > 0).sum() == 25  # a 5 x 5 footprint: the end taps weigh a quarter each
    torch.testing.assert_close(y[10, 8:13] / y[10, 10], torch.tensor([0.25, 1.0, 1.0, 1.0, 0.25]))
    torch.testing.assert_close(box_blur(torch.full((5, 7), 0.3), 3.3), torch.full((5, 7), 0.3))


@pytest.mark.parametrize("supersample", [1, 2])
def test_ground_sampler_is_sample_ground_of_its_textures_summed(supersample):
    """A map and a local change of it (zero padding), at two poses: the values and the gradients
    in the pose and the change are `sample_ground`'s (float64)."""
    gen = torch.Generator().manual_seed(4)
    texture = torch.rand(300, 400, generator=gen, dtype=torch.float64)
    change = torch.rand(40, 50, generator=gen, dtype=torch.float64)
    w2t = _w2t(-50.0, -37.5)
    w2t_change = w2t.clone()
    w2t_change[0, 2] -= 180.0  # the change's texel (0, 0) is the map's (180, 130)
    w2t_change[1, 2] -= 130.0
    pose = torch.tensor([[3.0, -2.0, 0.7], [10.0, 5.0, -2.0]], dtype=torch.float64)
    sampler = GroundSampler([w2t, w2t_change], [texture.shape, change.shape], supersample=supersample,
                            dtype=torch.float64)

    def both(sample, pose, change):
        out = sample(pose, change)
        weights = torch.rand(out.shape, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
        return out, torch.autograd.grad((out * weights).sum(), (pose, change))

    def reference(pose, change):
        return (sample_ground(texture, w2t, pose, None, supersample)
                + sample_ground(change, w2t_change, pose, None, supersample, padding_mode="zeros"))[:, 0]

    got, (gp, gc) = both(lambda p, c: sampler([texture, c], p), pose.clone().requires_grad_(True),
                         change.clone().requires_grad_(True))
    want, (wp, wc) = both(reference, pose.clone().requires_grad_(True), change.clone().requires_grad_(True))
    assert got.shape == (2, 84, 96)
    torch.testing.assert_close(got, want, atol=1e-10, rtol=0)
    torch.testing.assert_close(gp, wp, atol=1e-7, rtol=1e-9)
    torch.testing.assert_close(gc, wc, atol=1e-10, rtol=0)
    assert float(gc.abs().sum()) > 0  # the change is in view


def test_ground_sampler_refuses_mismatched_textures():
    with pytest.raises(ValueError, match=r"^one \(H, W\) shape per world_to_texel matrix; got 2 matrices and 1 shapes$"):
        GroundSampler([_w2t(0, 0), _w2t(0, 0)], [(10, 10)])
    with pytest.raises(ValueError, match=r"supersample must be a positive integer; got 0"):
        GroundSampler([_w2t(0, 0)], [(10, 10)], supersample=0)


@pytest.mark.parametrize("softness", [0.0, 1.0])
def test_cells_coverage_of_two_axes_is_each_axis_interval_coverage(softness):
    rows, cols = torch.arange(5, dtype=torch.float64), torch.arange(8, dtype=torch.float64) * 2.0
    lo, hi = torch.tensor([[0.5, 3.0]], dtype=torch.float64), torch.tensor([[3.4, 11.0]], dtype=torch.float64)
    both = cells_coverage(lo, hi, torch.cat([rows[:-1], cols[:-1]]), torch.cat([rows[1:], cols[1:]]), softness)
    assert both.shape == (1, 2, 4 + 7)
    torch.testing.assert_close(both[..., :4], interval_coverage(lo, hi, rows, softness))
    torch.testing.assert_close(both[..., 4:], interval_coverage(lo, hi, cols, softness))
