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

A patch on the ground, as the renderer forms its pixels (`patch_frame_stack` and the attack):

- The patch is a grid of flat gray cells: cell value ``p`` is drawn as the colour
  ``v = clip(round((p + 1) * 128), 0, 255)`` (`patch_levels`), and gymnasium's smoothscale
  turns a uniform ``v`` into ``v - 2`` (`SMOOTHSCALE_DARKENING`); `drawn_patch` applies both,
  with a straight-through gradient.
- Each 96x96 pixel is the *area average* of what the 1000x800 window shows in it. Cells are
  about one pixel wide, so bilinear sampling at the pixel centre is not that average: with
  ``supersample=s`` the patch is warped (nearest-upsampled by ``s``, so its cells stay flat)
  onto an ``s``-times finer grid and box-averaged back (`RENDER_SUPERSAMPLE`).
- The ground is drawn before the car and the dashboard: the patch only shows where they do not
  (``occlusion``: 1 on the car's and the dashboard's pixels, fractional on the car's edge). Rows
  ``DASHBOARD_ROW`` and below are always the dashboard.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
import torch.nn.functional as F
from kornia.geometry.transform import get_perspective_transform

from advrl.geometry.camera import (
    DASHBOARD_ROW,
    FULL_ZOOM,
    STATE_H,
    STATE_W,
    SX,
    SY,
    _zoom_tensor,
    camera_zoom,
    world_to_pixel,
    world_to_pixel_affine,
)
from advrl.geometry.gray import GRAY_HI, GRAY_LO, GRAY_SCALE

__all__ = [
    "GRAY_LO",
    "GRAY_HI",
    "GYMNASIUM_FILL_GROW",
    "RENDER_SUPERSAMPLE",
    "SMOOTHSCALE_DARKENING",
    "cell_grid",
    "cell_scale",
    "dashboard_occlusion",
    "drawn_patch",
    "patch_levels",
    "PatchGrids",
    "grow_polygon",
    "patch_corners_pixels",
    "warp_patch",
    "frame_patch",
    "sample_framed",
    "composite",
    "composite_window",
    "patch_frame_stack",
]


# How much larger (in 1000x800 window pixels, on every side) gymnasium draws a polygon.
GYMNASIUM_FILL_GROW = 0.5
# gymnasium's smoothscale (1000x800 -> 96x96, fixed point) turns a uniform colour v into v - 2.
SMOOTHSCALE_DARKENING = 2.0 / GRAY_SCALE
# Sub-samples per pixel side of the renderer's area average (tests/envs/test_ground_patch.py
# measures the composite against gymnasium's own rendering of the same patch).
RENDER_SUPERSAMPLE = 4
_TINY_COVER = 1e-6  # coverage below this counts as none when un-premultiplying


def patch_levels(patch) -> np.ndarray:
    """Normalised gray patch values -> the uint8 gray levels a printed patch has (and the renderer
    draws): ``clip(round((p + 1) * 128), 0, 255)``. Any array-like or tensor; NumPy out."""
    if isinstance(patch, torch.Tensor):
        patch = patch.detach().cpu().numpy()
    return np.clip(np.rint((np.asarray(patch, dtype=np.float64) + 1.0) * GRAY_SCALE), 0, 255).astype(np.uint8)


def drawn_patch(patch: torch.Tensor) -> torch.Tensor:
    """The patch's values as they come out of the renderer: quantised to `patch_levels` and
    darkened by `SMOOTHSCALE_DARKENING` (in normalised gray). The gradient passes straight
    through (d drawn / d patch = 1): the rounding is a step of 1/128."""
    levels = torch.clamp(torch.round((patch.detach() + 1.0) * GRAY_SCALE), 0, 255)
    drawn = torch.clamp(levels - 2.0, min=0.0) / GRAY_SCALE - 1.0
    return patch + (drawn - patch.detach())


@functools.lru_cache(maxsize=8)
def _dashboard(height: int, width: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    with torch.inference_mode(False), torch.no_grad():
        occ = torch.zeros(1, 1, height, width, dtype=dtype, device=device)
        occ[..., DASHBOARD_ROW:, :] = 1.0
        return occ


def dashboard_occlusion(height: int = STATE_H, width: int = STATE_W, dtype=torch.float32,
                        device: torch.device | str = "cpu") -> torch.Tensor:
    """``(1, 1, H, W)``: 1 on the dashboard rows (``>= DASHBOARD_ROW``), 0 above: the occlusion
    when the car's own pixels are not known (see `advrl.envs` for the renderer's exact one)."""
    return _dashboard(int(height), int(width), dtype, torch.device(device))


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
    patch: torch.Tensor,
    corners: torch.Tensor,
    size: tuple[int, int] = (STATE_H, STATE_W),
    origins: torch.Tensor | None = None,
    supersample: int = 1,
    cell_scale: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp ``patch`` onto the quadrilateral ``corners`` of an image of ``size``.

    Args:
        patch: ``(B, C, h, w)`` patch images (``B = 1`` is shared by every quadrilateral).
        corners: ``(B, 4, 2)`` continuous pixel ``(u, v)`` corners in the destination (camera
            convention: pixel ``(j, i)`` covers ``[i, i+1) x [j, j+1)``), matched to the patch's
            top-left, top-right, bottom-right, bottom-left corners.
        size: ``(H, W)`` of the output.
        origins: ``(B, 2)`` integer ``(column, row)``: then the output is only the ``size``
            window of the image whose top-left pixel is ``origins`` (the same values as the full
            image there; `PatchGrids.window` gives a window that holds the whole patch), for
            `composite_window`. None: the whole image.
        supersample: 1, bilinear sampling at the pixel centres; ``s > 1``, the renderer's area
            average: the patch nearest-upsampled by ``s`` (its cells stay flat), sampled on an
            ``s``-times finer grid and box-averaged (see the module docstring).
        cell_scale: ``(B, 2)`` from `cell_scale`: the cells keep their true size inside the grown
            outline, as gymnasium draws them one after another (None: stretched over it).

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
    s = _check_supersample(supersample)
    framed = frame_patch(patch, s)
    h, w = framed.shape[-2] - 2, framed.shape[-1] - 2
    # Patch outer corners (continuous 0..w, 0..h, +1 for the frame), then both sets in kornia's
    # pixel-centre coordinates (continuous - 0.5), the destination on the s-times finer grid.
    src = (
        torch.tensor(
            [[1.0, 1.0], [w + 1.0, 1.0], [w + 1.0, h + 1.0], [1.0, h + 1.0]], device=patch.device, dtype=dtype
        ).expand(batch, 4, 2)
        - 0.5
    )
    dst = corners * s - 0.5
    homography = get_perspective_transform(src, dst)
    fine = (int(size[0]) * s, int(size[1]) * s)
    grid = _sampling_grid(homography, fine, (h + 2, w + 2), None if origins is None else origins * s)
    if cell_scale is not None:
        grid = cell_grid(grid, cell_scale.expand(batch, 2), (h + 2, w + 2))
    return sample_framed(framed, grid, s)


def _check_supersample(supersample) -> int:
    if isinstance(supersample, bool) or not isinstance(supersample, (int, np.integer)) or not 1 <= supersample <= 16:
        raise ValueError(f"supersample={supersample!r} must be an int in 1..16")
    return int(supersample)


def frame_patch(patch: torch.Tensor, upsample: int = 1) -> torch.Tensor:
    """``(B, C, h, w)`` patch -> ``(B, C + 1, h + 2, w + 2)``: the patch and its all-ones mask, framed.

    With ``upsample=s`` the patch is first nearest-upsampled to ``(s h, s w)`` (each cell an
    ``s x s`` block: the renderer's flat cells), giving ``(B, C + 1, s h + 2, s w + 2)``.

    One warp serves patch and mask: both get a 1-pixel frame, the patch its own edge values
    (replicate), the all-ones mask zeros, and "border" padding continues that frame outward. So
    the mask is zero-padded (exactly 0 away from the quadrilateral) while the patch is not
    premultiplied by it: ``mask * warped`` is the alpha blend (a zero-padded patch would darken
    the edges twice).
    """
    if upsample > 1:
        patch = patch.repeat_interleave(upsample, dim=-2).repeat_interleave(upsample, dim=-1)
    b, _, h, w = patch.shape
    return torch.cat(
        [
            F.pad(patch, (1, 1, 1, 1), mode="replicate"),
            F.pad(torch.ones((b, 1, h, w), device=patch.device, dtype=patch.dtype), (1, 1, 1, 1)),
        ],
        dim=1,
    )


def sample_framed(framed: torch.Tensor, grid: torch.Tensor, supersample: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """A `frame_patch` output ``(B or 1, C + 1, h + 2, w + 2)`` sampled on ``grid`` ``(B, H, W, 2)``.

    Returns ``(warped (B, C, H, W), mask (B, 1, H, W))``, as `warp_patch`. With ``supersample=s``
    the grid is ``s`` times finer than the output: the premultiplied patch and the mask are
    box-averaged over ``s x s`` blocks (the renderer's area average), giving ``(B, C, H / s, W / s)``,
    and ``warped`` is un-premultiplied (``mask * warped`` is the averaged premultiplied colour).
    A ``(B, H, W, 4)`` grid holds the mask's grid and then the colour's (`cell_grid`): each is
    sampled on its own. Differentiable in ``framed`` and ``grid``.
    """
    if framed.shape[0] != grid.shape[0]:
        framed = framed.expand(grid.shape[0], -1, -1, -1)
    grid = grid.to(framed.dtype)
    if grid.shape[-1] == 4:
        sample = functools.partial(F.grid_sample, mode="bilinear", padding_mode="border", align_corners=True)
        # the mask channel is a constant: no gradient to it (only to its grid, when it has one)
        warped, mask = sample(framed[:, :-1], grid[..., 2:]), sample(framed[:, -1:].detach(), grid[..., :2])
    else:
        both = F.grid_sample(framed, grid, mode="bilinear", padding_mode="border", align_corners=True)
        warped, mask = both[:, :-1], both[:, -1:]
    if supersample == 1:
        return warped, mask
    cover = F.avg_pool2d(mask, supersample)
    return F.avg_pool2d(warped * mask, supersample) / cover.clamp_min(_TINY_COVER), cover


def cell_scale(rect_world, zoom, grow_window_px: float = GYMNASIUM_FILL_GROW):
    """How much larger the grown rectangle is than the rectangle, along the patch's columns and
    rows: ``(N, 2)`` for ``zoom`` ``(N,)`` (torch or NumPy, as ``zoom``).

    gymnasium draws the cells one after another (row-major from corner 0), each grown by
    ``grow_window_px`` window pixels, so a later cell paints over the edge of the one before: the
    cells keep their true size and start at the grown rectangle's corner 0, while the patch as a
    whole covers the grown rectangle (the last cells end ``2 * grow`` beyond the true grid).
    `cell_grid` turns that into the colour's sampling grid.
    """
    rect = np.asarray(rect_world.detach().cpu().numpy() if isinstance(rect_world, torch.Tensor) else rect_world,
                      dtype=np.float64).reshape(-1, 4, 2)[0]
    lengths = np.array([np.linalg.norm(rect[1] - rect[0]) + np.linalg.norm(rect[2] - rect[3]),
                        np.linalg.norm(rect[3] - rect[0]) + np.linalg.norm(rect[2] - rect[1])]) / 2.0
    if isinstance(zoom, torch.Tensor):
        grow = 2.0 * grow_window_px / zoom.reshape(-1, 1)
        return 1.0 + grow / torch.as_tensor(lengths, dtype=zoom.dtype, device=zoom.device)
    return 1.0 + 2.0 * grow_window_px / np.asarray(zoom, dtype=np.float64).reshape(-1, 1) / lengths


def cell_grid(grid: torch.Tensor, scale: torch.Tensor, framed_hw: tuple[int, int]) -> torch.Tensor:
    """A mask grid ``(N, H, W, 2)`` (normalised, of a framed patch of ``framed_hw``) -> ``(N, H, W, 4)``:
    the mask's grid, then the colour's, whose cells start at the same corner but are ``1 / scale``
    (`cell_scale`, ``(N, 2)``) as long. (`PatchGrids` folds the same map into its matrices.)"""
    hf, wf = framed_hw
    half = torch.tensor([(wf - 1) / 2.0, (hf - 1) / 2.0], dtype=grid.dtype, device=grid.device)
    scale = torch.as_tensor(scale, dtype=grid.dtype, device=grid.device)[:, None, None, :]
    colour = (0.5 + ((grid + 1) * half - 0.5) * scale) / half - 1
    return torch.cat([grid, colour], dim=-1)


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


def _sampling_grid(homography: torch.Tensor, size: tuple[int, int], src_hw: tuple[int, int],
                   origins: torch.Tensor | None = None) -> torch.Tensor:
    """kornia's ``warp_perspective(..., "bilinear", "border", align_corners=True)`` sampling grid.

    ``homography`` (B, 3, 3) maps source pixels to output pixels (pixel centres at integers);
    returns the (B, H, W, 2) normalised grid of `F.grid_sample` for an output of ``size`` from
    a ``src_hw`` image (or, with ``origins`` (B, 2), for the ``size`` windows at those
    (column, row) offsets). The same sampling as kornia (equal to float rounding, tested), with the
    output's pixel grid cached and the homography applied in pixel units: the attack warps one
    frame per decision, where kornia's per-call set-up (grid, normalisation matrices) cost more
    than the sampling itself.
    """
    height, width = size
    h_src, w_src = src_hw
    pts = _pixel_centres(height, width, homography.dtype, homography.device)
    inv = torch.linalg.inv(homography)
    if origins is not None:  # window pixel (x, y) is image pixel (x + ox, y + oy): fold it into inv
        offset = inv[:, :, :2] @ origins.to(inv.dtype)[:, :, None]  # inv @ [[1, 0, ox], [0, 1, oy], [0, 0, 1]]
        inv = torch.cat([inv[:, :, :2], inv[:, :, 2:] + offset], dim=2)
    src = pts @ inv.transpose(1, 2)  # (B, H * W, 3): output pixel -> image pixel
    src = src[..., :2] / src[..., 2:]
    scale = torch.tensor([2.0 / (w_src - 1), 2.0 / (h_src - 1)], dtype=src.dtype, device=src.device)
    return (src * scale - 1).reshape(homography.shape[0], height, width, 2)


def composite(frames: torch.Tensor, warped: torch.Tensor, mask: torch.Tensor, lo: float = GRAY_LO,
              hi: float = GRAY_HI, occlusion: torch.Tensor | None = None) -> torch.Tensor:
    """Paste a warped patch into frames: ``clip(frames * (1 - m) + m * warped, lo, hi)``, with
    ``m = mask * (1 - occlusion)``: the patch lies under whatever ``occlusion`` covers.

    Args:
        frames: ``(B, C, H, W)`` frames (normalised gray by default, valid range ``[lo, hi]``).
        warped: ``(B, C, H, W)`` warped patch (broadcastable to ``frames``).
        mask: ``(B, 1, H, W)`` mask in ``[0, 1]`` (broadcastable to ``frames``).
        lo, hi: the valid range of the frame encoding; defaults ``-1`` and ``255/128 - 1``.
        occlusion: ``(B, 1, H, W)`` (broadcastable) share of each pixel drawn over the ground
            (the car, the dashboard): the patch shows in ``1 - occlusion`` of it. None: nothing.

    Returns:
        ``(B, C, H, W)`` composited frames in ``[lo, hi]``; where ``mask == 0`` or ``occlusion == 1``
        and the frame is in range it equals ``frames`` exactly.
    """
    if occlusion is not None:
        mask = mask * (1 - occlusion)
    out = frames * (1 - mask) + mask * warped
    return torch.clamp(out, lo, hi)


def composite_window(frames: torch.Tensor, warped: torch.Tensor, mask: torch.Tensor, origins: torch.Tensor,
                     lo: float = GRAY_LO, hi: float = GRAY_HI, occlusion: torch.Tensor | None = None) -> torch.Tensor:
    """`composite` of a patch warped into windows (``warp_patch(..., origins=...)``).

    Args:
        frames: ``(B, C, H, W)`` frames.
        warped, mask: ``(B, C, h, w)`` and ``(B, 1, h, w)`` windows of the warped patch and mask.
        origins: ``(B, 2)`` integer ``(column, row)`` of each window's top-left pixel; the
            windows must lie inside the frames.
        occlusion: ``(B, 1, H, W)`` full-frame occlusion (see `composite`), or None.

    Returns:
        ``(B, C, H, W)``: equal to `composite` with the full-size warp whenever the mask is zero
        outside the windows (and the frames are in range). Differentiable in ``frames``,
        ``warped`` and ``mask``: the work (and the gradient's) is the windows', not the frames'.
    """
    b, c, height, width = frames.shape
    h, w = warped.shape[-2:]
    if b == 1 and not (torch.is_grad_enabled() and any(
            x is not None and x.requires_grad for x in (frames, warped, mask, occlusion))):
        # one frame, no gradient (the simulator pass): the window as a slice, the same numbers
        col, row = (int(v) for v in origins.reshape(2).tolist())
        occ = None if occlusion is None else occlusion[..., row:row + h, col:col + w].to(frames.dtype)
        out = frames.clone()
        out[..., row:row + h, col:col + w] = composite(frames[..., row:row + h, col:col + w], warped, mask, lo, hi,
                                                       occ)
        return out
    origins = origins.to(device=frames.device, dtype=torch.long)
    rows = origins[:, 1, None] + torch.arange(h, device=frames.device)  # (B, h)
    cols = origins[:, 0, None] + torch.arange(w, device=frames.device)  # (B, w)
    flat = (rows[:, :, None] * width + cols[:, None, :]).reshape(b, 1, h * w).expand(b, c, h * w)
    pixels = frames.reshape(b, c, height * width)
    region = pixels.gather(2, flat)
    occ = None
    if occlusion is not None:
        occ = occlusion.to(frames.dtype).reshape(occlusion.shape[0], 1, height * width)
        occ = occ.expand(b, 1, height * width).gather(2, flat[:, :1])
    new = composite(region, warped.reshape(b, -1, h * w), mask.reshape(b, 1, h * w), lo, hi, occ)
    return pixels.scatter(2, flat, new).reshape(b, c, height, width)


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
    occlusion: torch.Tensor | None = None,
    supersample: int = RENDER_SUPERSAMPLE,
    drawn: bool = True,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Patch every frame of a K-frame stack, each with its own car pose (one batched warp), as
    the renderer would draw the patch on the ground (see the module docstring).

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
        occlusion: ``(B, K, H, W)`` share of each pixel drawn over the ground (the car and the
            dashboard: `advrl.envs.window.EpisodeWindow.occlusions` has the renderer's own);
            None: the dashboard rows only (`dashboard_occlusion`).
        supersample: the area average's sub-samples per pixel side (1: bilinear at the centres).
        drawn: the patch as the renderer draws it (`drawn_patch`: quantised, darkened); False:
            its values as they are.

    Returns:
        ``(B, K, H, W)`` patched stack (and the coverage mask, before occlusion, if
        ``return_mask``). Differentiable in ``patch``, ``poses`` (and ``times``, ``rect_world``).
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
    if drawn:
        patch = drawn_patch(patch)
    h, w = patch.shape[-2:]
    flat_patch = patch.expand(b, 1, h, w)[:, None].expand(b, k, 1, h, w).reshape(b * k, 1, h, w)
    scale = None
    if supersample > 1 and grow_window_px:
        t_flat = times if isinstance(times, torch.Tensor) and times.dim() > 0 else None
        zoom = _zoom_tensor(t_flat if t_flat is not None else times, b * k, flat_poses.to(torch.float64))
        scale = cell_scale(rect, zoom, grow_window_px)
    warped, mask = warp_patch(flat_patch, corners, size=(height, width), supersample=supersample, cell_scale=scale)
    if occlusion is None:
        occ = dashboard_occlusion(height, width, mask.dtype, mask.device)
    else:
        if not isinstance(occlusion, torch.Tensor) or occlusion.shape != (b, k, height, width):
            raise ValueError(f"occlusion must have shape (B, K, H, W) = ({b}, {k}, {height}, {width}); "
                             f"got {tuple(getattr(occlusion, 'shape', ()))}")
        occ = occlusion.to(device=mask.device, dtype=mask.dtype).reshape(b * k, 1, height, width)
    out = composite(stack.reshape(b * k, 1, height, width), warped, mask, lo=lo, hi=hi, occlusion=occ)
    out = out.reshape(b, k, height, width)
    if return_mask:
        return out, mask.reshape(b, k, height, width)
    return out


@functools.lru_cache(maxsize=64)
def _window_points(wh: int, ww: int, s: int) -> np.ndarray:
    """(3, s*wh * s*ww) float32, read-only: a (wh, ww) window's fine-grid pixel centres (``s`` per
    pixel side), in the window's own (coarse) kornia coordinates, homogeneous; shared by every
    `PatchGrids` with that window (an EOT iteration places a patch on K new rectangles)."""
    ys, xs = np.meshgrid((np.arange(wh * s) + 0.5) / s - 0.5, (np.arange(ww * s) + 0.5) / s - 0.5, indexing="ij")
    pts = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)]).astype(np.float32)
    pts.flags.writeable = False
    return pts


class PatchGrids:
    """Where a patch on one world rectangle lands in each frame: windowed `sample_framed` grids.

    The closed-loop attack's simulator pass patches one frame per decision, as the car moves,
    where torch's per-call cost of `patch_corners_pixels` + `warp_patch` outweighs the
    arithmetic. Here the patch -> world homography (the patch onto the grown rectangle) depends
    only on the zoom and is cached, and each frame adds one affine world -> pixel matrix
    (`world_to_pixel_affine`) and the grid, in NumPy float64, with no gradient. The grid covers
    only a ``window`` (h, w) of the frame that holds the whole patch and its mask at any pose
    (sized from the rectangle at full zoom), placed per frame at ``origins``: sampling and
    compositing (`composite_window`) then cost the window's pixels, not the frame's. The
    result equals `warp_patch(patch, patch_corners_pixels(rect, pose, t))` to float rounding
    (tested).

    Args:
        rect_world: ``(4, 2)`` world corners, in `patch_corners_pixels`' order.
        patch_hw: ``(h, w)`` of the patch.
        size: ``(H, W)`` of the frames.
        grow_window_px: see `patch_corners_pixels`.
        supersample: see `warp_patch`: the grids are ``supersample`` times finer than the
            window, for `sample_framed(frame_patch(patch, supersample), grids, supersample)`.
        cells: lay the cells out as gymnasium draws them (`cell_scale`: the grids then hold the
            colour's grid too); None: with the area average (``supersample > 1``).
    """

    def __init__(self, rect_world, patch_hw: tuple[int, int], size: tuple[int, int] = (STATE_H, STATE_W),
                 grow_window_px: float = GYMNASIUM_FILL_GROW, supersample: int = 1, cells: bool | None = None):
        self.rect = np.asarray(rect_world, dtype=np.float64).reshape(4, 2)
        self.supersample = s = _check_supersample(supersample)
        # the renderer's cell layout (`cell_scale`): by default with the area average
        self.cells = bool(s > 1 if cells is None else cells) and grow_window_px > 0
        self.patch_hw = (int(patch_hw[0]), int(patch_hw[1]))
        self.h, self.w = self.patch_hw[0] * s, self.patch_hw[1] * s  # the (upsampled) patch the grids sample
        self.size = (int(size[0]), int(size[1]))
        self.grow = float(grow_window_px)
        self._scale = np.array([2.0 / (self.w + 1), 2.0 / (self.h + 1)])  # framed patch: w + 2, h + 2 pixels
        # The framed patch's outer pixel centres: the mask is nonzero only strictly inside them.
        self._outline = np.array([[0.0, 0.0, 1.0], [self.w + 1.0, 0.0, 1.0], [self.w + 1.0, self.h + 1.0, 1.0],
                                  [0.0, self.h + 1.0, 1.0]]).T
        self._by_zoom: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        # The window: the outline's extent at the largest zoom (the pixel size only grows with
        # the zoom), rotated any way, + 3 pixels for the floor at each side and rounding.
        outline = self._world_outline(FULL_ZOOM)
        diameter = max(np.linalg.norm(a - b) for a in outline for b in outline)
        self.window = (min(self.size[0], int(np.ceil(diameter * FULL_ZOOM * SY)) + 3),
                       min(self.size[1], int(np.ceil(diameter * FULL_ZOOM * SX)) + 3))
        self._pts = _window_points(*self.window, s)

    def _homography(self, zoom: float) -> np.ndarray:
        """The framed patch's pixel centres -> world homography (3, 3) onto the grown rectangle."""
        if zoom not in self._by_zoom:
            rect = torch.as_tensor(self.rect, dtype=torch.float64)[None]
            if self.grow:
                rect = grow_polygon(rect, self.grow / zoom)
            w, h = self.w, self.h
            src = torch.tensor([[[0.5, 0.5], [w + 0.5, 0.5], [w + 0.5, h + 0.5], [0.5, h + 0.5]]], dtype=torch.float64)
            self._by_zoom[zoom] = get_perspective_transform(src, rect)[0].numpy()
        return self._by_zoom[zoom]

    def _world_outline(self, zoom: float) -> np.ndarray:
        out = self._homography(zoom) @ self._outline
        return (out[:2] / out[2:]).T

    def _placed(self, poses, times) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3, 3) framed patch -> image pixel-centre homographies, (N, 2) origins, (N,) in_view."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        n = poses.shape[0]
        ts = None if times is None else np.broadcast_to(np.asarray(times, np.float64), (n,))
        affine = world_to_pixel_affine(poses, ts)
        zooms = np.full(n, FULL_ZOOM) if ts is None else camera_zoom(ts)
        height, width = self.size
        wh, ww = self.window
        shift = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])  # to kornia's pixel centres
        homs = np.empty((n, 3, 3))
        origins = np.empty((n, 2), dtype=np.int64)
        in_view = np.empty(n, dtype=bool)
        for i in range(n):
            homs[i] = shift @ affine[i] @ self._homography(float(zooms[i]))
            q = homs[i] @ self._outline
            x, y = q[0] / q[2], q[1] / q[2]  # the outline in pixel centres: the mask is 0 on and beyond it
            in_view[i] = not (x.max() <= 0 or x.min() >= width - 1 or y.max() <= 0 or y.min() >= height - 1)
            origins[i] = (int(np.clip(np.floor(x.min()), 0, width - ww)), int(np.clip(np.floor(y.min()), 0, height - wh)))
        return homs, origins, in_view

    def tight(self, pose, time=None) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """One frame's `__call__` (pose (1, 3) or (3,), time scalar, (1,) or None), its window cut to
        the whole pixels the patch can cover in that frame: the box of the patch's outline with a
        pixel to spare on each side, inside the window. The grid holds the window's values there
        (the same arithmetic on the same numbers, then sliced) and the patch's mask is exactly zero
        outside the box, so pasting with it gives the same frame; there is less to sample and to
        composite (the window holds the patch at any heading, and is cut by the frame's edges).

        Returns (grid (1, s h', s w', C) float32, origin (1, 2) long of the box's top-left pixel,
        in_view (1,)); an out-of-view frame gets the window's grid shape with no rows (0, ...).
        """
        homs, origins, in_view = self._placed(pose, time)
        if len(homs) != 1:
            raise ValueError(f"PatchGrids.tight places one frame; got {len(homs)} poses")
        hom, origin, s = homs[0], origins[0], self.supersample
        wh, ww = self.window
        q = hom @ self._outline
        x, y = q[0] / q[2], q[1] / q[2]  # the outline in pixel centres: the mask is 0 on and beyond it
        c0, c1 = max(int(np.floor(x.min())) - 1 - origin[0], 0), min(int(np.ceil(x.max())) + 2 - origin[0], ww)
        r0, r1 = max(int(np.floor(y.min())) - 1 - origin[1], 0), min(int(np.ceil(y.max())) + 2 - origin[1], wh)
        if not in_view[0] or c1 <= c0 or r1 <= r0:
            return (torch.zeros(1, 0, ww * s, 4 if self.cells else 2), torch.from_numpy(origins),
                    np.zeros(1, dtype=bool))
        scale = None
        if self.cells:  # the renderer's cells (see `cell_scale`), as `__call__`
            ts = None if time is None else np.broadcast_to(np.asarray(time, np.float64), (1,))
            scale = cell_scale(self.rect, np.full(1, FULL_ZOOM) if ts is None else camera_zoom(ts), self.grow)
        grid = np.empty((1, (r1 - r0) * s, (c1 - c0) * s, 2 if scale is None else 4), dtype=np.float32)
        inv = np.linalg.inv(hom)
        inv[:, 2] += inv[:, :2] @ origin.astype(np.float64)
        mats = [inv]
        if scale is not None:
            kx, ky = scale[0]
            mats.append(np.array([[kx, 0.0, 0.5 - 0.5 * kx], [0.0, ky, 0.5 - 0.5 * ky], [0.0, 0.0, 1.0]]) @ inv)
        for j, m in enumerate(mats):
            m = m.copy()
            m[:2] *= self._scale[:, None]
            # the box's points only (each grid value is the same 3-term product as the window's)
            pts = self._pts.reshape(3, wh * s, ww * s)[:, r0 * s:r1 * s, c0 * s:c1 * s].reshape(3, -1)
            src = (m.astype(np.float32) @ pts).reshape(3, (r1 - r0) * s, (c1 - c0) * s)
            grid[0, ..., 2 * j] = src[0] / src[2] - 1
            grid[0, ..., 2 * j + 1] = src[1] / src[2] - 1
        box = np.array([[origin[0] + c0, origin[1] + r0]], dtype=np.int64)
        return torch.from_numpy(grid), torch.from_numpy(box), in_view

    def windows(self, poses, times=None) -> tuple[torch.Tensor, np.ndarray]:
        """poses (N, 3), times (N,) or None -> (origins (N, 2) long, in_view (N,)): where the
        ``window`` sits in each frame, without the grids (for `warp_patch(..., origins=)`)."""
        _, origins, in_view = self._placed(poses, times)
        return torch.from_numpy(origins), in_view

    def __call__(self, poses, times=None) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """poses (N, 3), times (N,) or None -> (grids (N, s h, s w, 2) float32, origins (N, 2) long, in_view (N,)).

        ``grids`` are `sample_framed` grids of the ``window`` at ``origins`` (column, row), ``s``
        = ``supersample`` times finer; ``in_view`` is False where the patch's mask is zero on the
        whole frame (such a frame can be passed through unpatched).
        """
        homs, origins, in_view = self._placed(poses, times)
        wh, ww = (v * self.supersample for v in self.window)
        scale = None
        if self.cells:  # the renderer's cells (see `cell_scale`)
            ts = None if times is None else np.broadcast_to(np.asarray(times, np.float64), (len(homs),))
            scale = cell_scale(self.rect, np.full(len(homs), FULL_ZOOM) if ts is None else camera_zoom(ts), self.grow)
        grids = np.empty((len(homs), wh, ww, 2 if scale is None else 4), dtype=np.float32)
        for i, hom in enumerate(homs):
            inv = np.linalg.inv(hom)  # image pixel -> framed patch pixel
            inv[:, 2] += inv[:, :2] @ origins[i].astype(np.float64)  # window pixel -> image pixel first
            mats = [inv]
            if scale is not None:  # the colour's framed pixel: 0.5 + (mask's - 0.5) * scale (`cell_grid`)
                kx, ky = scale[i]
                mats.append(np.array([[kx, 0.0, 0.5 - 0.5 * kx], [0.0, ky, 0.5 - 0.5 * ky], [0.0, 0.0, 1.0]]) @ inv)
            for j, m in enumerate(mats):
                m = m.copy()
                m[:2] *= self._scale[:, None]  # to grid_sample's [-1, 1] (the -1 after the division)
                src = m.astype(np.float32) @ self._pts  # (3, h * w), rows contiguous
                grids[i, ..., 2 * j] = (src[0] / src[2] - 1).reshape(wh, ww)
                grids[i, ..., 2 * j + 1] = (src[1] / src[2] - 1).reshape(wh, ww)
        return torch.from_numpy(grids), torch.from_numpy(origins), in_view
