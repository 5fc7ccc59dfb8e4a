"""Warp an adversarial patch onto the ground of the 96x96 state and paste it into frames (psi).

A world rectangle (4 world corners) is projected with `advrl.geometry.camera.world_to_pixel`,
the patch image is mapped onto the projected quadrilateral by a perspective transform
(kornia's `get_perspective_transform`, then bilinear sampling as kornia's `warp_perspective`), and a warped all-ones image
is the mask: ``o_m = o * (1 - mask) + mask * patch``.

Corner order: the 4 corners of a rectangle are matched, in order, to the patch's top-left,
top-right, bottom-right and bottom-left corners (patch column index grows from corner 0 to 1,
row index from corner 1 to 2).

Pixel conventions: `advrl.geometry.camera` returns continuous coordinates with pixel ``(j, i)``
covering ``[i, i+1) x [j, j+1)``; kornia puts pixel centres at integers (``align_corners=True``),
so both the patch corners and the projected corners are shifted by -0.5 before the homography.
The patch's outer edges (continuous ``0`` and ``w``, ``h``) then land on the projected corners,
and with zero padding the bilinear mask is 0.5 exactly on the rectangle's edge: ``mask > 0.5``
holds at the pixels whose centre is inside the projected rectangle, which is where gymnasium's
renderer shades a pixel more than half (checked against the renderer in
``tests/geometry/test_camera_vs_renderer.py``).

Gymnasium's rasteriser: ``pygame.gfxdraw`` truncates the window-space vertices to integers and
fills the end pixels of every span inclusively, so a polygon is drawn about half a window pixel
larger on every side than its exact outline (0.048 state px in u, 0.06 in v). That is a 4 %
area bias for a 30-pixel rectangle. `patch_corners_pixels` and `patch_frame_stack` reproduce it
by default (``grow_window_px=GYMNASIUM_FILL_GROW`` = 0.5); pass ``grow_window_px=0`` for the exact
outline.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from kornia.geometry.transform import get_perspective_transform

# The agent's frames are normalised gray g = rgb . [0.299, 0.587, 0.114] / 128 - 1.
from advrl.envs.wrappers import GRAY_HI, GRAY_LO
from advrl.geometry.camera import STATE_H, STATE_W, _zoom_tensor, world_to_pixel

__all__ = [
    "GRAY_LO",
    "GRAY_HI",
    "GYMNASIUM_FILL_GROW",
    "grow_polygon",
    "patch_corners_pixels",
    "warp_patch",
    "composite",
    "patch_frame_stack",
]


# How much larger (in 1000x800 window pixels, on every side) gymnasium draws a polygon.
GYMNASIUM_FILL_GROW = 0.5


def _check_rect(rect_world: torch.Tensor) -> torch.Tensor:
    """``(4, 2)`` or ``(B, 4, 2)`` -> ``(B', 4, 2)`` (B' = 1 for a shared rectangle)."""
    if not isinstance(rect_world, torch.Tensor):
        raise TypeError(
            f"rect_world must be a torch.Tensor of shape (4, 2) or (B, 4, 2); got {type(rect_world).__name__}"
        )
    shape = tuple(rect_world.shape)
    if rect_world.dim() == 2:
        rect_world = rect_world[None]
    if rect_world.dim() != 3 or rect_world.shape[-2:] != (4, 2):
        raise ValueError(f"rect_world must have shape (4, 2) or (B, 4, 2) (4 corners, x y); got {shape}")
    return rect_world


def grow_polygon(poly: torch.Tensor, distance: torch.Tensor | float) -> torch.Tensor:
    """Offset every edge of convex polygons outward by ``distance`` (inward if negative).

    Args:
        poly: ``(B, N, 2)`` convex polygons, either orientation, no repeated vertices.
        distance: ``(B,)`` or scalar offset, in the polygon's units.

    Returns:
        ``(B, N, 2)`` vertices of the offset polygons (same order). Differentiable.
    """
    nxt = torch.roll(poly, -1, dims=1)
    edge = nxt - poly  # edge i runs from vertex i to vertex i + 1
    area2 = (poly[..., 0] * nxt[..., 1] - nxt[..., 0] * poly[..., 1]).sum(-1)  # > 0: counter-clockwise
    sign = torch.where(area2 >= 0, 1.0, -1.0).to(poly.dtype)[:, None, None]
    normal = torch.stack([edge[..., 1], -edge[..., 0]], dim=-1) * sign  # outward
    normal = normal / normal.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(poly.dtype).tiny)
    prev = torch.roll(normal, 1, dims=1)  # the normal of the edge ending at vertex i
    miter = (normal + prev) / (1.0 + (normal * prev).sum(-1, keepdim=True))
    if not isinstance(distance, torch.Tensor):
        distance = torch.tensor(float(distance), dtype=poly.dtype, device=poly.device)
    distance = distance.to(device=poly.device, dtype=poly.dtype).reshape(-1, 1, 1)
    return poly + distance * miter


def patch_corners_pixels(
    rect_world: torch.Tensor,
    pose: torch.Tensor,
    t: torch.Tensor | float | None = None,
    grow_window_px: float = GYMNASIUM_FILL_GROW,
) -> torch.Tensor:
    """Project a world rectangle's 4 corners into the state of each car pose.

    Args:
        rect_world: ``(4, 2)`` (shared by every pose) or ``(B, 4, 2)`` world corners, in the order
            patch top-left, top-right, bottom-right, bottom-left (a convex quadrilateral).
        pose: ``(B, 3)`` car poses ``(x, y, heading=hull.angle)``.
        t: ``(B,)`` or scalar simulated time for the zoom animation; None = full zoom.
        grow_window_px: offset the rectangle's edges outward by this many 1000x800 window pixels,
            as gymnasium's rasteriser does (default `GYMNASIUM_FILL_GROW` = 0.5, see the module
            docstring); 0 gives the exact projected outline.

    Returns:
        ``(B, 4, 2)`` continuous pixel ``(u, v)`` corners (camera convention, see
        `advrl.geometry.camera`).
    """
    rect = _check_rect(rect_world)
    if pose.dim() == 1:
        pose = pose[None]
    if pose.dim() != 2 or pose.shape[-1] != 3:
        raise ValueError(f"pose must have shape (B, 3) = (x, y, heading); got {tuple(pose.shape)}")
    if rect.shape[0] not in (1, pose.shape[0]):
        raise ValueError(
            f"rect_world has batch size {rect.shape[0]} (shape {tuple(rect_world.shape)}) "
            f"but pose has batch size {pose.shape[0]}"
        )
    if grow_window_px:
        dtype = torch.promote_types(pose.dtype, rect.dtype)
        if not dtype.is_floating_point:
            dtype = torch.get_default_dtype()
        zoom = _zoom_tensor(t, pose.shape[0], pose.to(dtype))
        rect = grow_polygon(
            rect.to(device=pose.device, dtype=zoom.dtype).expand(pose.shape[0], 4, 2), grow_window_px / zoom
        )
    return world_to_pixel(rect, pose, t)


def warp_patch(
    patch: torch.Tensor, corners: torch.Tensor, size: tuple[int, int] = (STATE_H, STATE_W)
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp ``patch`` onto the quadrilateral ``corners`` of an image of ``size``.

    Args:
        patch: ``(B, C, h, w)`` patch images (``B = 1`` is shared by every quadrilateral).
        corners: ``(B, 4, 2)`` continuous pixel ``(u, v)`` corners in the destination (camera
            convention: pixel ``(j, i)`` covers ``[i, i+1) x [j, j+1)``), matched to the patch's
            top-left, top-right, bottom-right, bottom-left corners.
        size: ``(H, W)`` of the output.

    Returns:
        ``(warped, mask)``: ``(B, C, H, W)`` bilinearly warped patch and ``(B, 1, H, W)`` warped
        all-ones mask in ``[0, 1]``. The mask is zero-padded: exactly 0 away from the
        quadrilateral, 0.5 on its edges, ramping over one patch pixel. ``warped`` is *not*
        premultiplied by the mask (outside the quadrilateral it continues the patch's edge values),
        so it is only meaningful where ``mask > 0``: use ``mask * warped`` (see `composite`).
        Differentiable in ``patch`` and ``corners``.

    Note:
        ``mask > 0.5`` marks the pixels whose centre is inside the quadrilateral, except at its
        corners when the patch is strongly upscaled (a patch pixel spans more than ~1.4 state
        pixels), where the bilinear product of the two edge ramps can drop below 0.5.
    """
    if not isinstance(patch, torch.Tensor) or patch.dim() != 4:
        raise ValueError(f"patch must have shape (B, C, h, w); got {tuple(getattr(patch, 'shape', ()))}")
    if not isinstance(corners, torch.Tensor) or corners.dim() != 3 or corners.shape[-2:] != (4, 2):
        raise ValueError(
            f"corners must have shape (B, 4, 2) (4 corners, u v); got {tuple(getattr(corners, 'shape', ()))}"
        )
    batch = corners.shape[0]
    if patch.shape[0] != batch:
        if patch.shape[0] == 1:
            patch = patch.expand(batch, -1, -1, -1)
        else:
            raise ValueError(
                f"patch has batch size {patch.shape[0]} (shape {tuple(patch.shape)}) "
                f"but corners has batch size {batch} (shape {tuple(corners.shape)})"
            )
    dtype = torch.promote_types(patch.dtype, corners.dtype)
    if not dtype.is_floating_point:
        dtype = torch.get_default_dtype()
    patch = patch.to(dtype=dtype)
    corners = corners.to(device=patch.device, dtype=dtype)
    _, c, h, w = patch.shape
    # One warp for patch and mask: both get a 1-pixel frame, the patch its own edge values
    # (replicate), the all-ones mask zeros, and "border" padding continues that frame outward. So
    # the mask is zero-padded (exactly 0 away from the quadrilateral) while the patch is not
    # premultiplied by it: ``mask * warped`` is the alpha blend (a zero-padded patch would darken
    # the edges twice).
    framed = torch.cat(
        [
            F.pad(patch, (1, 1, 1, 1), mode="replicate"),
            F.pad(torch.ones((batch, 1, h, w), device=patch.device, dtype=dtype), (1, 1, 1, 1)),
        ],
        dim=1,
    )
    # Patch outer corners (continuous 0..w, 0..h, +1 for the frame), then both sets in kornia's
    # pixel-centre coordinates (continuous - 0.5).
    src = (
        torch.tensor(
            [[1.0, 1.0], [w + 1.0, 1.0], [w + 1.0, h + 1.0], [1.0, h + 1.0]], device=patch.device, dtype=dtype
        ).expand(batch, 4, 2)
        - 0.5
    )
    dst = corners - 0.5
    homography = get_perspective_transform(src, dst)
    both = _warp_perspective(framed, homography, tuple(size))
    return both[:, :c], both[:, c:]


@functools.lru_cache(maxsize=8)
def _pixel_centres(height: int, width: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``(H * W, 3)`` homogeneous pixel centres ``(x, y, 1)`` in kornia's integer convention."""
    with torch.inference_mode(False), torch.no_grad():  # a plain constant, usable with autograd later
        ys, xs = torch.meshgrid(
            torch.arange(height, dtype=dtype, device=device),
            torch.arange(width, dtype=dtype, device=device),
            indexing="ij",
        )
        return torch.stack([xs, ys, torch.ones_like(xs)], -1).reshape(-1, 3)


def _warp_perspective(image: torch.Tensor, homography: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """kornia's ``warp_perspective(image, homography, size, "bilinear", "border", align_corners=True)``.

    The same sampling (equal to float rounding, tested), with the output's pixel grid cached and
    the homography applied in pixel units: the attack warps one frame per decision, where
    kornia's per-call set-up (grid, normalisation matrices) cost more than the sampling itself.
    """
    b, _, h_src, w_src = image.shape
    height, width = size
    pts = _pixel_centres(height, width, homography.dtype, homography.device)
    src = pts @ torch.linalg.inv(homography).transpose(1, 2)  # (B, H * W, 3): output pixel -> image pixel
    src = src[..., :2] / src[..., 2:]
    scale = torch.tensor([2.0 / (w_src - 1), 2.0 / (h_src - 1)], dtype=src.dtype, device=src.device)
    grid = (src * scale - 1).reshape(b, height, width, 2)
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=True)


def composite(
    frames: torch.Tensor,
    warped: torch.Tensor,
    mask: torch.Tensor,
    lo: float = GRAY_LO,
    hi: float = GRAY_HI,
) -> torch.Tensor:
    """Paste a warped patch into frames: ``clip(frames * (1 - mask) + mask * warped, lo, hi)``.

    Args:
        frames: ``(B, C, H, W)`` frames (normalised gray by default, valid range ``[lo, hi]``).
        warped: ``(B, C, H, W)`` warped patch (broadcastable to ``frames``).
        mask: ``(B, 1, H, W)`` mask in ``[0, 1]`` (broadcastable to ``frames``).
        lo, hi: the valid range of the frame encoding; defaults ``-1`` and ``255/128 - 1``.

    Returns:
        ``(B, C, H, W)`` composited frames in ``[lo, hi]``; where ``mask == 0`` and the frame is in
        range it equals ``frames`` exactly.
    """
    out = frames * (1 - mask) + mask * warped
    return torch.clamp(out, lo, hi)


def patch_frame_stack(
    stack: torch.Tensor,
    patch: torch.Tensor,
    rect_world: torch.Tensor,
    poses: torch.Tensor,
    times: torch.Tensor | float | None = None,
    lo: float = GRAY_LO,
    hi: float = GRAY_HI,
    return_mask: bool = False,
    grow_window_px: float = GYMNASIUM_FILL_GROW,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Patch every frame of a K-frame stack, each with its own car pose (one batched warp).

    Args:
        stack: ``(B, K, H, W)`` frame stacks (normalised gray).
        patch: ``(B, 1, h, w)`` or ``(1, 1, h, w)`` patch, in the frame encoding.
        rect_world: ``(4, 2)`` (shared) or ``(B, 4, 2)`` world rectangle corners (patch top-left,
            top-right, bottom-right, bottom-left).
        poses: ``(B, K, 3)`` car pose ``(x, y, heading)`` at which each frame was drawn.
        times: ``(B, K)`` simulated time of each frame (zoom animation), a scalar, or None (full
            zoom).
        lo, hi: valid range of the frame encoding (see `composite`).
        return_mask: also return the ``(B, K, H, W)`` mask.
        grow_window_px: see `patch_corners_pixels` (default: grow as gymnasium draws polygons).

    Returns:
        ``(B, K, H, W)`` patched stack (and the mask if ``return_mask``). Differentiable in
        ``patch``, ``poses`` (and ``times``, ``rect_world``).
    """
    if not isinstance(stack, torch.Tensor) or stack.dim() != 4:
        raise ValueError(f"stack must have shape (B, K, H, W); got {tuple(getattr(stack, 'shape', ()))}")
    b, k, height, width = stack.shape
    if not isinstance(poses, torch.Tensor) or poses.shape != (b, k, 3):
        raise ValueError(
            f"poses must have shape (B, K, 3) = ({b}, {k}, 3) to match stack {tuple(stack.shape)}; "
            f"got {tuple(getattr(poses, 'shape', ()))}"
        )
    if not isinstance(patch, torch.Tensor) or patch.dim() != 4 or patch.shape[1] != 1:
        raise ValueError(
            f"patch must have shape (B, 1, h, w) or (1, 1, h, w); got {tuple(getattr(patch, 'shape', ()))}"
        )
    if patch.shape[0] not in (1, b):
        raise ValueError(
            f"patch has batch size {patch.shape[0]} (shape {tuple(patch.shape)}) but stack has {b}"
        )
    rect = _check_rect(rect_world)
    if rect.shape[0] not in (1, b):
        raise ValueError(
            f"rect_world has batch size {rect.shape[0]} (shape {tuple(rect_world.shape)}) but stack has {b}"
        )
    if times is not None and isinstance(times, torch.Tensor) and times.dim() > 0:
        if times.shape != (b, k):
            raise ValueError(f"times must have shape (B, K) = ({b}, {k}); got {tuple(times.shape)}")
        times = times.reshape(b * k)

    flat_poses = poses.reshape(b * k, 3)
    flat_rect = rect.expand(b, 4, 2)[:, None].expand(b, k, 4, 2).reshape(b * k, 4, 2)
    corners = patch_corners_pixels(flat_rect, flat_poses, times, grow_window_px)  # (B*K, 4, 2)
    h, w = patch.shape[-2:]
    flat_patch = patch.expand(b, 1, h, w)[:, None].expand(b, k, 1, h, w).reshape(b * k, 1, h, w)
    warped, mask = warp_patch(flat_patch, corners, size=(height, width))
    out = composite(stack.reshape(b * k, 1, height, width), warped, mask, lo=lo, hi=hi)
    out = out.reshape(b, k, height, width)
    if return_mask:
        return out, mask.reshape(b, k, height, width)
    return out
