"""The patch warp's own sampling against kornia's."""

from __future__ import annotations

import torch


def test_warp_matches_kornias_warp_perspective():
    """Our cached-grid sampling is kornia's warp_perspective (bilinear, border, align_corners)."""
    from kornia.geometry.transform import get_perspective_transform, warp_perspective

    from advrl.geometry.patch import _warp_perspective

    torch.manual_seed(3)
    image = torch.rand(3, 2, 27, 32, dtype=torch.float64)
    src = torch.tensor([[0.5, 0.5], [30.5, 0.5], [30.5, 25.5], [0.5, 25.5]], dtype=torch.float64).expand(3, 4, 2)
    dst = torch.tensor([[30.0, 20.0], [60.0, 22.0], [65.0, 50.0], [25.0, 45.0]], dtype=torch.float64)
    dst = dst + torch.randn(3, 4, 2, dtype=torch.float64)
    hom = get_perspective_transform(src, dst).requires_grad_(True)
    ref = warp_perspective(image, hom, dsize=(96, 80), mode="bilinear", padding_mode="border", align_corners=True)
    out = _warp_perspective(image, hom, (96, 80))
    torch.testing.assert_close(out, ref)
    w = torch.rand_like(ref)
    (g_ref,) = torch.autograd.grad((ref * w).sum(), hom)
    (g,) = torch.autograd.grad((out * w).sum(), hom)
    torch.testing.assert_close(g, g_ref)
