"""The patch warp's own sampling against kornia's."""

from __future__ import annotations

import pytest
import torch

from advrl.geometry.patch import GRAY_HI, GRAY_LO


def test_warp_matches_kornias_warp_perspective():
    """Our cached sampling grid, bilinear with border padding, is kornia's warp_perspective (align_corners)."""
    from kornia.geometry.transform import get_perspective_transform, warp_perspective

    from advrl.geometry.patch import _sampling_grid

    torch.manual_seed(3)
    image = torch.rand(3, 2, 27, 32, dtype=torch.float64)
    src = torch.tensor([[0.5, 0.5], [30.5, 0.5], [30.5, 25.5], [0.5, 25.5]], dtype=torch.float64).expand(3, 4, 2)
    dst = torch.tensor([[30.0, 20.0], [60.0, 22.0], [65.0, 50.0], [25.0, 45.0]], dtype=torch.float64)
    dst = dst + torch.randn(3, 4, 2, dtype=torch.float64)
    hom = get_perspective_transform(src, dst).requires_grad_(True)
    ref = warp_perspective(image, hom, dsize=(96, 80), mode="bilinear", padding_mode="border", align_corners=True)
    grid = _sampling_grid(hom, (96, 80), tuple(image.shape[-2:]))
    out = torch.nn.functional.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=True)
    torch.testing.assert_close(out, ref)
    w = torch.rand_like(ref)
    (g_ref,) = torch.autograd.grad((ref * w).sum(), hom)
    (g,) = torch.autograd.grad((out * w).sum(), hom)
    torch.testing.assert_close(g, g_ref)


def test_world_to_pixel_affine_is_world_to_pixel():
    import numpy as np

    from advrl.geometry.camera import world_to_pixel, world_to_pixel_affine

    torch.manual_seed(0)
    pose = torch.randn(6, 3, dtype=torch.float64) * torch.tensor([50.0, 50.0, 3.0], dtype=torch.float64)
    times = torch.tensor([0.0, 0.2, 0.7, 1.0, 3.0, 40.0], dtype=torch.float64)
    pts = pose[:, None, :2] + torch.randn(6, 5, 2, dtype=torch.float64) * 20
    for t in (times, None):
        ref = world_to_pixel(pts, pose, t).numpy()
        a = world_to_pixel_affine(pose.numpy(), None if t is None else t.numpy())
        out = np.einsum("nij,nkj->nki", a[:, :2, :2], pts.numpy()) + a[:, None, :2, 2]
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-9)
        assert np.all(a[:, 2] == [0.0, 0.0, 1.0])


def test_patch_grids_place_the_patch_as_warp_patch():
    """The simulator pass's NumPy placement, in windows, = the differentiable full-frame warp (float64)."""
    from advrl.geometry.patch import (
        PatchGrids,
        composite,
        composite_window,
        frame_patch,
        patch_corners_pixels,
        sample_framed,
        warp_patch,
    )

    torch.manual_seed(1)
    phi = torch.tensor([[5.0, 20.0], [-5.0, 20.0], [-5.0, 10.0], [5.0, 10.0]], dtype=torch.float64)
    # in view (zoom animation, turned, near an edge: the window clamps), out of view
    poses = torch.tensor([[0.0, 0.0, 0.0], [1.0, -2.0, 0.3], [3.0, 0.0, -0.5], [20.0, 0.0, 0.1],
                          [0.0, 5.0, 2.0], [500.0, 0.0, 0.0]], dtype=torch.float64)
    times = torch.tensor([0.3, 5.0, 5.0, 1.2, 3.0, 3.0], dtype=torch.float64)
    patch = (torch.rand(1, 1, 25, 30, dtype=torch.float64) * 1.8 - 0.9)
    frames = torch.rand(6, 1, 96, 96, dtype=torch.float64) * (GRAY_HI - GRAY_LO) + GRAY_LO
    ref_w, ref_m = warp_patch(patch, patch_corners_pixels(phi, poses, times))
    ref = composite(frames, ref_w, ref_m)
    place = PatchGrids(phi.numpy(), (25, 30))
    grids, origins, in_view = place(poses.numpy(), times.numpy())
    assert place.window[0] < 96 and place.window[1] < 96, "the window is smaller than the frame"
    assert grids.dtype == torch.float32 and grids.shape == (6, *place.window, 2) and origins.shape == (6, 2)
    assert in_view.tolist() == [True, True, True, True, True, False]
    w, m = sample_framed(frame_patch(patch), grids.double())
    out = composite_window(frames, w, m, origins)
    torch.testing.assert_close(out, ref, rtol=0, atol=2e-4)
    assert (ref_m.flatten(1).amax(1)[:5] == 1).all() and ref_m[5].abs().max() == 0  # the patch is there
    # the whole mask lies inside each window
    wh, ww = place.window
    for i in range(5):
        ox, oy = origins[i].tolist()
        assert ref_m[i, 0, oy:oy + wh, ox:ox + ww].sum() == pytest.approx(ref_m[i].sum().item(), rel=1e-9)


def test_windowed_warp_and_composite_equal_the_full_frame_ones_with_gradients():
    from advrl.geometry.patch import PatchGrids, composite, composite_window, patch_corners_pixels, warp_patch

    torch.manual_seed(2)
    phi = torch.tensor([[5.0, 20.0], [-5.0, 20.0], [-5.0, 10.0], [5.0, 10.0]], dtype=torch.float64)
    poses = torch.tensor([[0.0, 0.0, 0.0], [1.0, -2.0, 0.3], [0.0, 5.0, 2.0]], dtype=torch.float64,
                         requires_grad=True)
    patch = (torch.rand(1, 1, 25, 30, dtype=torch.float64) * 1.8 - 0.9).requires_grad_(True)
    frames = (torch.rand(3, 1, 96, 96, dtype=torch.float64) * (GRAY_HI - GRAY_LO) + GRAY_LO).requires_grad_(True)
    place = PatchGrids(phi.numpy(), (25, 30))
    _, origins, _ = place(poses.detach().numpy(), None)
    corners = patch_corners_pixels(phi, poses, None)
    full = composite(frames, *warp_patch(patch, corners))
    win = composite_window(frames, *warp_patch(patch, corners, size=place.window, origins=origins), origins)
    torch.testing.assert_close(win, full)
    wts = torch.rand_like(full)
    g_full = torch.autograd.grad((full * wts).sum(), (patch, poses, frames), retain_graph=True)
    g_win = torch.autograd.grad((win * wts).sum(), (patch, poses, frames))
    for a, b in zip(g_win, g_full, strict=True):
        torch.testing.assert_close(a, b)
