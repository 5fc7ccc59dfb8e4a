"""The agent's view as batched differentiable torch functions: the ground sampled from a top-down
texture through psi, layers composited over it, soft-edged dashboard bars.

These are the pieces of `advrl.envs.view_renderer.ViewRenderer` (which knows gymnasium's car,
colours and dashboard); here only geometry and pixel formation, kornia style: every function
takes and returns batched tensors and is differentiable in its floating inputs.

- `sample_ground`: a texture ``(C, H, W)`` whose texel ``(row, col)`` covers world points mapped
  by ``world_to_texel`` into ``[col, col+1) x [row, row+1)``, sampled at ``supersample x
  supersample`` points per state pixel (bilinear, `torch.nn.functional.grid_sample`) and
  averaged: gymnasium's smoothscale is an area average of its window, and the sub-samples' mean
  is that average's quadrature. Gradients reach the pose through the sampling grid (an affine
  map of the pose: `pixel_to_world_matrix`). `box_blur` prefilters a texture, so that fewer
  samples (one, at the pixel's centre) stand for that mean. `GroundSampler` is the same sampling
  at full zoom for a fixed pixel layout and fixed texture places, with every pose-independent
  tensor made once (for frames drawn one at a time).
- `cell_cover` and `paint_cells`: a patch of ``(h, w)`` flat cells laid on such a texture at a
  world quadrilateral Phi (the bilinear subdivision of its 4 corners, as
  `advrl.envs.ground_patch.cell_quads`), each texel taking the cells its sub-points fall in:
  differentiable in the cells' values.
- `interval_coverage` and `soft_bars`: the area share of each pixel that axis-aligned bars cover,
  with optionally smoothed edges, for the dashboard's indicator bars.
- `over`: one layer over another.

Pixel convention: `advrl.geometry.camera`'s (pixel ``(j, i)`` covers ``[i, i+1) x [j, j+1)``).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from advrl.geometry.camera import (
    CAR_WINDOW,
    DASHBOARD_ROW,
    FULL_ZOOM,
    STATE_W,
    SX,
    SY,
    WINDOW_H,
    _check_pose,
    _zoom_tensor,
)

__all__ = [
    "SCENE_SIZE",
    "pixel_to_world_matrix",
    "sample_ground",
    "GroundSampler",
    "box_blur",
    "inverse_bilinear",
    "cell_cover",
    "paint_cells",
    "interval_coverage",
    "cells_coverage",
    "soft_bars",
    "over",
]

SCENE_SIZE = (DASHBOARD_ROW, STATE_W)  # (84, 96): the state's rows above the dashboard


def pixel_to_world_matrix(pose: torch.Tensor, t: torch.Tensor | float | None = None) -> torch.Tensor:
    """`advrl.geometry.camera.pixel_to_world` as homogeneous matrices.

    Args:
        pose: ``(B, 3)`` car poses ``(x, y, heading)``.
        t: ``(B,)``, a scalar or None (full zoom): the simulated time, for the zoom.

    Returns:
        ``(B, 3, 3)`` ``M`` with ``M @ (u, v, 1) = (x, y, 1)`` for continuous state pixels
        ``(u, v)``. Differentiable in ``pose`` and ``t``.
    """
    pose = _check_pose(pose)
    if not pose.dtype.is_floating_point:
        pose = pose.to(torch.get_default_dtype())
    zoom = _zoom_tensor(t, pose.shape[0], pose)
    a = -pose[:, 2]
    c, s = torch.cos(a), torch.sin(a)
    # r = ((u / SX - Wx) / zoom, (WINDOW_H - v / SY - Wy) / zoom), world = R(-a) r + car
    kx, ky = 1.0 / (SX * zoom), -1.0 / (SY * zoom)
    rx0, ry0 = -CAR_WINDOW[0] / zoom, (WINDOW_H - CAR_WINDOW[1]) / zoom
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    rows = [
        torch.stack([c * kx, s * ky, c * rx0 + s * ry0 + pose[:, 0]], -1),
        torch.stack([-s * kx, c * ky, -s * rx0 + c * ry0 + pose[:, 1]], -1),
        torch.stack([zero, zero, one], -1),
    ]
    return torch.stack(rows, dim=1)


def _as_matrix(m: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``(2, 3)`` or ``(3, 3)`` affine -> ``(3, 3)`` on ``like``'s device and dtype."""
    m = torch.as_tensor(m).to(device=like.device, dtype=like.dtype)
    if m.shape == (2, 3):
        m = torch.cat([m, torch.tensor([[0.0, 0.0, 1.0]], dtype=m.dtype, device=m.device)])
    if m.shape != (3, 3):
        raise ValueError(f"world_to_texel must be a (2, 3) or (3, 3) affine matrix; got shape {tuple(m.shape)}")
    return m


def sample_ground(
    texture: torch.Tensor,
    world_to_texel: torch.Tensor,
    pose: torch.Tensor,
    t: torch.Tensor | float | None = None,
    supersample: int = 4,
    size: tuple[int, int] = SCENE_SIZE,
    padding_mode: str = "border",
) -> torch.Tensor:
    """The ground of the state of each pose: the texture's area average over each pixel.

    Args:
        texture: ``(C, H, W)`` (or ``(H, W)``, read as ``C = 1``) top-down texture; texel
            ``(row, col)`` covers the texel coordinates ``[col, col+1) x [row, row+1)``.
        world_to_texel: ``(2, 3)`` or ``(3, 3)`` affine map of world ``(x, y, 1)`` to continuous
            texel ``(col, row, 1)``.
        pose: ``(B, 3)`` car poses ``(x, y, heading)``.
        t: ``(B,)``, a scalar or None (full zoom): the simulated time, for the zoom.
        supersample: ``s``: ``s x s`` bilinear samples per pixel (at the centres of its ``s x s``
            sub-cells), averaged.
        size: ``(rows, cols)``: the top-left part of the state to form (default the scene rows
            above the dashboard, ``(84, 96)``).
        padding_mode: beyond the texture: ``"border"``, its edge texels continue (callers check
            coverage); ``"zeros"``, zero (for a texture that is a local change of another:
            sampling is linear in the texture, so the two samples add up).

    Returns:
        ``(B, C, rows, cols)``, in the texture's units. Differentiable in ``texture`` and ``pose``
        (and ``t``).
    """
    if texture.dim() == 2:
        texture = texture[None]
    if texture.dim() != 3:
        raise ValueError(f"texture must have shape (C, H, W) or (H, W); got {tuple(texture.shape)}")
    s = int(supersample)
    if s < 1 or s != supersample:
        raise ValueError(f"supersample must be a positive integer; got {supersample!r}")
    rows, cols = (int(v) for v in size)
    channels, height, width = texture.shape
    pose = _check_pose(pose)
    dtype = torch.promote_types(texture.dtype, pose.dtype)
    pose = pose.to(device=texture.device, dtype=dtype)
    batch = pose.shape[0]
    w2t = _as_matrix(world_to_texel, pose)
    # sub-sample centres in state pixels, then texel coordinates normalised as grid_sample reads
    # them (align_corners=False: texel i spans [i, i+1), so x_n = 2 col / W - 1)
    to_in = torch.tensor([[2 / width, 0, -1], [0, 2 / height, -1], [0, 0, 1]], dtype=dtype, device=pose.device)
    theta = to_in @ w2t @ pixel_to_world_matrix(pose, t)  # (B, 3, 3): pixel (u, v, 1) -> normalised
    u = (torch.arange(cols * s, dtype=dtype, device=pose.device) + 0.5) / s
    v = (torch.arange(rows * s, dtype=dtype, device=pose.device) + 0.5) / s
    # affine in (u, v), built by broadcasting (cheaper than affine_grid's batched matmul); the
    # poses' grids are stacked as rows of one image, so that all read one texture (no copies of it)
    by_row = theta[:, None, :2, 1] * v[None, :, None] + theta[:, None, :2, 2]  # (B, rows s, 2)
    grid = theta[:, None, None, :2, 0] * u[None, None, :, None] + by_row[:, :, None, :]  # (B, rows s, cols s, 2)
    grid = grid.reshape(1, batch * rows * s, cols * s, 2)
    out = F.grid_sample(texture[None].to(dtype), grid, mode="bilinear", padding_mode=padding_mode, align_corners=False)
    out = out.reshape(channels, batch, rows * s, cols * s)
    out = out[0, :, None] if channels == 1 else out.transpose(0, 1)
    return F.avg_pool2d(out, s) if s > 1 else out


class GroundSampler:
    """`sample_ground` at full zoom (``t >= 1`` s) of one or more 2-D textures at fixed places,
    their samples summed, with what does not depend on the pose made once: each pixel's
    sub-sample offsets in the car's frame, and the map of ``(cos h, sin h, x, y, 1)`` to the
    textures' sampling grids. A frame then costs a few torch ops (two trig, one small matmul,
    two broadcast products and one ``grid_sample`` per texture), where `sample_ground` builds the
    pixel-to-world matrix per call.

    A texture after the first may be sampled over a box of the output only (``boxes``): a local
    change of the map, zero beyond the pixels its texels reach, adds nothing elsewhere, so it is
    sampled where it can show and added there.

    Args:
        world_to_texels: one ``(2, 3)`` or ``(3, 3)`` affine world -> texel ``(col, row)`` per texture.
        shapes: ``(H, W)`` of each texture.
        padding_modes: each texture's beyond its edge, as in `sample_ground` (default: the first
            ``"border"``, the others ``"zeros"``: a map and local changes of it).
        supersample, size: as in `sample_ground`.
        dtype, device: of the grids (the textures' dtype).
    """

    def __init__(self, world_to_texels, shapes, padding_modes=None, supersample: int = 1,
                 size: tuple[int, int] = SCENE_SIZE, dtype: torch.dtype = torch.float32, device="cpu"):
        s = int(supersample)
        if s < 1 or s != supersample:
            raise ValueError(f"supersample must be a positive integer; got {supersample!r}")
        if len(world_to_texels) != len(shapes) or not shapes:
            raise ValueError(f"one (H, W) shape per world_to_texel matrix; got {len(world_to_texels)} matrices "
                             f"and {len(shapes)} shapes")
        self.shapes = [tuple(int(v) for v in hw) for hw in shapes]
        self.padding_modes = (["border"] + ["zeros"] * (len(shapes) - 1) if padding_modes is None
                              else list(padding_modes))
        self.supersample, self.size = s, tuple(int(v) for v in size)
        self._z_to_coefficients = torch.cat([self.z_to_coefficients(m, hw) for m, hw in zip(
            world_to_texels, self.shapes, strict=True)], 2).reshape(5, -1).to(device=device, dtype=dtype)  # (5, 3 * 2 n)
        rows, cols = self.size
        u = (torch.arange(cols * s, dtype=torch.float64) + 0.5) / s
        v = (torch.arange(rows * s, dtype=torch.float64) + 0.5) / s
        # state pixel (u, v) -> the car's frame at full zoom (`pixel_to_world_matrix`'s r): r_x
        # depends on the column alone, r_y on the row alone, so a grid is two broadcast products
        self._r_x = ((u / SX - CAR_WINDOW[0]) / FULL_ZOOM).to(device=device, dtype=dtype)  # (cols s,)
        self._r_y = ((WINDOW_H - v / SY - CAR_WINDOW[1]) / FULL_ZOOM).to(device=device, dtype=dtype)  # (rows s,)
        self._one = torch.ones(1, 1, dtype=dtype, device=device)

    def __call__(self, textures, pose: torch.Tensor, boxes=None) -> torch.Tensor:
        """The textures' samples summed (sampling is linear in the texture).

        Args:
            textures: one ``(H, W)`` texture per matrix given at construction, in ``dtype``.
            pose: ``(B, 3)`` car poses ``(x, y, heading)`` in ``dtype``.
            boxes: None, or one entry per texture: None (the whole output) or the output pixels
                ``(row0, row1, col0, col1)`` (half-open) outside which the texture samples zero
                (the first texture's must be None).

        Returns:
            ``(B, rows, cols)``. Differentiable in ``textures`` and ``pose``.
        """
        coefficients = self.coefficients(pose)
        out = None
        for i, texture in enumerate(textures):
            box = None if boxes is None else boxes[i]
            if out is None:
                if box is not None:
                    raise ValueError("the first texture (the map) is sampled over the whole output: its box must be None")
                out = self.sample(i, texture, coefficients)
            else:
                out = self.add(out, self.sample(i, texture, coefficients, box), box)
        return self.pool(out)

    @staticmethod
    def z_to_coefficients(world_to_texel, shape) -> torch.Tensor:
        """``(5, 3, 2)`` float64: a texture's ``(H, W)`` ``shape`` and world -> texel map -> the linear
        map of ``z = (cos h, sin h, x, y, 1)`` to its grid's ``(c_x, c_y, c_1)`` (`coefficients`)."""
        h, w = (int(v) for v in shape)
        # world (x, y, 1) -> grid_sample's normalised (x_n, y_n): (2, 3)
        a = torch.tensor([[2 / w, 0, -1], [0, 2 / h, -1]], dtype=torch.float64) @ _as_matrix(
            world_to_texel, torch.zeros(0, dtype=torch.float64))
        # the car-frame point (r_x, r_y, 1) -> world is [[c, -s, x], [s, c, y], [0, 0, 1]]: linear
        # in z = (c, s, x, y, 1); its basis matrices E_m, as (r_x, r_y, 1) -> world (x, y, 1) rows
        basis = torch.zeros(5, 3, 3, dtype=torch.float64)
        basis[0, 0, 0] = basis[0, 1, 1] = 1.0  # c
        basis[1, 0, 1], basis[1, 1, 0] = 1.0, -1.0  # s
        basis[2, 2, 0] = basis[3, 2, 1] = basis[4, 2, 2] = 1.0  # x, y, 1
        return basis @ a.T

    def sample_rows(self, textures: torch.Tensor, z_to_coefficients: torch.Tensor, pose: torch.Tensor,
                    box=None) -> torch.Tensor:
        """Each batch row's own texture (zeros beyond its edge), in one ``grid_sample``.

        Args:
            textures: ``(B, H, W)`` one texture per row, in ``dtype``.
            z_to_coefficients: ``(B, 5, 6)``: each row's `z_to_coefficients` (for its texture's
                place and the ``(H, W)`` frame it lies in), in ``dtype``.
            pose: ``(B, 3)`` car poses.
            box: the output pixels ``(row0, row1, col0, col1)`` to sample (None: all).

        Returns:
            ``(B, rows' s, cols' s)``, not yet averaged over the sub-samples (`pool`).
            Differentiable in ``textures`` and ``pose``.
        """
        rows, cols = self.size
        s = self.supersample
        r0, r1, c0, c1 = (0, rows, 0, cols) if box is None else box
        batch = pose.shape[0]
        z = torch.cat([torch.cos(pose[:, 2:3]), torch.sin(pose[:, 2:3]), pose[:, :2], self._one.expand(batch, 1)], 1)
        cx, cy, c_1 = torch.bmm(z[:, None], z_to_coefficients).view(batch, 3, 1, 1, 2).unbind(1)
        by_row = torch.addcmul(c_1, self._r_y[r0 * s:r1 * s, None, None], cy)  # (B, rows', 1, 2)
        grid = torch.addcmul(by_row, self._r_x[c0 * s:c1 * s, None], cx)  # (B, rows', cols', 2)
        return F.grid_sample(textures[:, None], grid, mode="bilinear", padding_mode="zeros",
                             align_corners=False)[:, 0]

    def coefficients(self, pose: torch.Tensor) -> list:
        """``(B, 3)`` poses -> per texture ``(c_x, c_y, c_1)``, each ``(B, 1, 1, 2)``: its sampling
        grid ``r_x c_x + r_y c_y + c_1`` at each output pixel's car-frame point ``(r_x, r_y)``."""
        batch = pose.shape[0]
        z = torch.cat([torch.cos(pose[:, 2:3]), torch.sin(pose[:, 2:3]), pose[:, :2], self._one.expand(batch, 1)], 1)
        per_texture = (z @ self._z_to_coefficients).view(batch, 3, -1, 1, 1, 2).unbind(2)
        return [c.unbind(1) for c in per_texture]

    def sample(self, i: int, texture: torch.Tensor, coefficients: list, box=None) -> torch.Tensor:
        """Texture ``i`` sampled at its grid of `coefficients` over the output pixels ``box``
        (None: all): ``(B, rows' s, cols' s)``, not yet averaged over the sub-samples (`pool`)."""
        rows, cols = self.size
        s = self.supersample
        r0, r1, c0, c1 = (0, rows, 0, cols) if box is None else box
        cx, cy, c_1 = coefficients[i]
        batch = cx.shape[0]
        by_row = torch.addcmul(c_1, self._r_y[r0 * s:r1 * s, None, None], cy)  # (B, rows', 1, 2)
        grid = torch.addcmul(by_row, self._r_x[c0 * s:c1 * s, None], cx)  # (B, rows', cols', 2)
        h, w = (r1 - r0) * s, (c1 - c0) * s  # the poses' grids stacked as rows of one image
        return F.grid_sample(texture[None, None], grid.reshape(1, batch * h, w, 2), mode="bilinear",
                             padding_mode=self.padding_modes[i], align_corners=False).view(batch, h, w)

    def add(self, out: torch.Tensor, sample: torch.Tensor, box=None, rows=None) -> torch.Tensor:
        """``out`` (B, rows s, cols s) plus a `sample` over ``box`` (None: all) of the batch rows
        ``rows`` (a slice; None: all); elsewhere ``out`` stays as it is (it gains zeros)."""
        if box is None and rows is None:
            return out + sample
        s = self.supersample
        r0, r1, c0, c1 = (0, self.size[0], 0, self.size[1]) if box is None else box
        b0, b1, _ = (0, len(out), 1) if rows is None else rows.indices(len(out))
        pad = (c0 * s, (self.size[1] - c1) * s, r0 * s, (self.size[0] - r1) * s, b0, len(out) - b1)
        return out + F.pad(sample, pad)

    def pool(self, out: torch.Tensor) -> torch.Tensor:
        """``(B, rows s, cols s)`` sub-samples -> ``(B, rows, cols)``: their means per pixel."""
        s = self.supersample
        return F.avg_pool2d(out[:, None], s)[:, 0] if s > 1 else out


def box_blur(texture: torch.Tensor, width: float) -> torch.Tensor:
    """A separable box filter ``width`` texels wide (fractional widths weigh the end taps by
    their overlap), the border texels continued beyond the edges.

    Args:
        texture: ``(H, W)`` or ``(C, H, W)``.
        width: the box's side in texels (``<= 1``: the texture as it is).

    Returns:
        The filtered texture, same shape. Differentiable (linear) in ``texture``.
    """
    if width <= 1.0:
        return texture
    half = int(math.ceil(width / 2 - 0.5))
    k = np.arange(-half, half + 1)
    taps = np.clip(np.minimum(k + 0.5, width / 2) - np.maximum(k - 0.5, -width / 2), 0.0, None)
    taps = torch.tensor(taps / taps.sum(), dtype=texture.dtype, device=texture.device)
    x = texture if texture.dim() == 3 else texture[None]
    x = x[:, None]  # (C, 1, H, W)
    x = F.conv2d(F.pad(x, (half, half, 0, 0), mode="replicate"), taps.view(1, 1, 1, -1))
    x = F.conv2d(F.pad(x, (0, 0, half, half), mode="replicate"), taps.view(1, 1, -1, 1))
    return x[:, 0] if texture.dim() == 3 else x[0, 0]


def inverse_bilinear(quad: np.ndarray, points: np.ndarray, iterations: int = 8) -> np.ndarray:
    """Patch coordinates of world points in a convex quadrilateral's bilinear parametrisation.

    Args:
        quad: ``(4, 2)`` corners ``c0..c3`` (patch top-left, top-right, bottom-right, bottom-left).
        points: ``(N, 2)`` world points.
        iterations: Newton steps at most (exact for a parallelogram after one); they stop once a
            step moves no point by more than 1e-12.

    Returns:
        ``(N, 2)`` ``(a, b)`` with ``(1-a)(1-b) c0 + a(1-b) c1 + a b c2 + (1-a) b c3 = point``:
        ``a`` runs along the patch's columns (c0 -> c1), ``b`` along its rows (c0 -> c3); both in
        ``[0, 1]`` inside the quadrilateral. NumPy float64, no gradient.
    """
    c0, c1, c2, c3 = (np.asarray(quad, dtype=np.float64)[i] for i in range(4))
    p = np.asarray(points, dtype=np.float64)
    e1, e3, e13 = c1 - c0, c3 - c0, c0 - c1 + c2 - c3
    ab = np.zeros((len(p), 2))
    for _ in range(iterations):
        a, b = ab[:, :1], ab[:, 1:]
        r = c0 + a * e1 + b * e3 + a * b * e13 - p  # (N, 2)
        ja, jb = e1 + b * e13, e3 + a * e13  # d/da, d/db: (N, 2) each
        det = ja[:, 0] * jb[:, 1] - ja[:, 1] * jb[:, 0]
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        da = (r[:, 0] * jb[:, 1] - r[:, 1] * jb[:, 0]) / det
        db = (ja[:, 0] * r[:, 1] - ja[:, 1] * r[:, 0]) / det
        ab = ab - np.stack([da, db], -1)
        if len(p) and max(np.abs(da).max(), np.abs(db).max()) < 1e-12:  # converged: further steps change rounding only
            break
    return ab


def cell_cover(
    phi,
    hw: tuple[int, int],
    world_to_texel,
    texture_hw: tuple[int, int],
    grow: float = 0.0,
    subsamples: int = 2,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Which texels a patch of flat cells at Phi covers, and by which cells.

    Each texel is probed at ``subsamples x subsamples`` points; a point whose patch coordinates
    (`inverse_bilinear`) lie in the grown patch belongs to a cell. Cells are laid out as gymnasium
    draws them, one after another row-major, each grown by ``grow`` world units: they keep their
    size and start at the grown outline's corner 0, the last ones ending ``2 * grow`` further
    (see `advrl.geometry.patch.cell_scale`).

    Args:
        phi: ``(4, 2)`` world corners (patch top-left, top-right, bottom-right, bottom-left).
        hw: ``(h, w)`` cells.
        world_to_texel: ``(2, 3)`` or ``(3, 3)`` affine world -> texel ``(col, row)``.
        texture_hw: ``(H, W)`` of the texture (points outside it are dropped).
        grow: world units by which the renderer grows each cell's outline.
        subsamples: probe points per texel side.

    Returns:
        ``(texel, cell, weight)``: ``(P,)`` int64 flat texel indices (``row * W + col``),
        ``(P,)`` int64 flat cell indices (``row * w + col``), ``(P,)`` float64 share of the texel
        (``1 / subsamples**2`` each; a texel may appear several times). For `paint_cells`.
    """
    q = np.asarray(phi.detach().cpu().numpy() if isinstance(phi, torch.Tensor) else phi, dtype=np.float64)
    m = np.asarray(world_to_texel.detach().cpu().numpy() if isinstance(world_to_texel, torch.Tensor)
                   else world_to_texel, dtype=np.float64)
    m = np.vstack([m[:2], [0.0, 0.0, 1.0]])
    h, w = (int(v) for v in hw)
    height, width = (int(v) for v in texture_hw)
    texels = q @ m[:2, :2].T + m[:2, 2]  # (4, 2) texel (col, row)
    margin = 1.0 + 2.0 * grow * float(np.abs(m[:2, :2]).max())
    c_lo, r_lo = np.floor(texels.min(0) - margin).astype(int)
    c_hi, r_hi = np.ceil(texels.max(0) + margin).astype(int)
    c_lo, r_lo = max(c_lo, 0), max(r_lo, 0)
    c_hi, r_hi = min(c_hi, width), min(r_hi, height)
    if c_hi <= c_lo or r_hi <= r_lo:
        empty = torch.zeros(0, dtype=torch.int64)
        return empty, empty, torch.zeros(0, dtype=torch.float64)
    n = int(subsamples)
    offsets = (np.arange(n) + 0.5) / n
    cols = (np.arange(c_lo, c_hi)[:, None] + offsets).ravel()
    rows = (np.arange(r_lo, r_hi)[:, None] + offsets).ravel()
    cc, rr = np.meshgrid(cols, rows)  # (rows, cols) probe points in texel coordinates
    probes = np.stack([cc.ravel(), rr.ravel()], -1)
    world = (probes - m[:2, 2]) @ np.linalg.inv(m[:2, :2]).T
    ab = inverse_bilinear(q, world)
    len_a = (np.linalg.norm(q[1] - q[0]) + np.linalg.norm(q[2] - q[3])) / 2.0
    len_b = (np.linalg.norm(q[3] - q[0]) + np.linalg.norm(q[2] - q[1])) / 2.0
    ga, gb = grow / len_a, grow / len_b
    a, b = ab[:, 0], ab[:, 1]
    inside = (a >= -ga) & (a < 1.0 + ga) & (b >= -gb) & (b < 1.0 + gb)
    col = np.clip(np.floor((a[inside] + ga) * w), 0, w - 1).astype(np.int64)
    row = np.clip(np.floor((b[inside] + gb) * h), 0, h - 1).astype(np.int64)
    texel = np.floor(probes[inside]).astype(np.int64)
    flat_texel = texel[:, 1] * width + texel[:, 0]
    weight = np.full(len(flat_texel), 1.0 / (n * n))
    return torch.from_numpy(flat_texel), torch.from_numpy(row * w + col), torch.from_numpy(weight)


def paint_cells(
    texture: torch.Tensor, texel: torch.Tensor, cell: torch.Tensor, weight: torch.Tensor, values: torch.Tensor
) -> torch.Tensor:
    """Lay cells on a texture: each listed texel share takes its cell's value.

    Args:
        texture: ``(H, W)`` texture.
        texel, cell, weight: ``(P,)`` from `cell_cover`.
        values: ``(h, w)`` (or any shape with ``h * w`` elements) cell values, in the texture's units.

    Returns:
        ``(H, W)``: a new texture, ``texture * (1 - c) + sum of weight * value`` per texel
        (``c`` the texel's covered share). Differentiable in ``texture`` and ``values``.
    """
    flat = values.reshape(-1).to(texture.dtype)
    base = texture.reshape(-1)
    w = weight.to(device=texture.device, dtype=texture.dtype)
    delta = w * (flat[cell.to(texture.device)] - base[texel.to(texture.device)])
    return base.index_add(0, texel.to(texture.device), delta).reshape(texture.shape)


def interval_coverage(lo: torch.Tensor, hi: torch.Tensor, edges: torch.Tensor, softness: float = 0.0) -> torch.Tensor:
    """The share of each cell ``[edges[p], edges[p+1])`` that the interval ``[lo, hi)`` covers.

    Args:
        lo, hi: ``(*)`` interval ends (``hi < lo`` covers nothing).
        edges: ``(P + 1,)`` increasing cell boundaries.
        softness: 0, the exact overlap; ``> 0``: each end of the interval is a linear ramp this
            wide (in the edges' units), centred on it, so that an end inside a cell has a gradient
            spread over its neighbours too (exact for intervals longer than ``softness``).

    Returns:
        ``(*, P)`` in ``[0, 1]``. Differentiable in ``lo`` and ``hi``.
    """
    return cells_coverage(lo, hi, edges[:-1], edges[1:], softness)


def cells_coverage(lo: torch.Tensor, hi: torch.Tensor, starts: torch.Tensor, ends: torch.Tensor,
                   softness: float = 0.0) -> torch.Tensor:
    """`interval_coverage` of cells given by their ``(P,)`` ``starts`` and ``ends`` (``ends >
    starts``; the cells need not be adjacent, e.g. two axes' cells in one call)."""
    lo, hi = lo[..., None], hi[..., None]
    a, b = starts, ends
    length = b - a
    if softness <= 0:
        return (torch.minimum(b, hi) - torch.maximum(a, lo)).clamp(min=0.0) / length

    def ramp_integral(x):
        # the integral from -inf of clamp(z / softness + 1/2, 0, 1): 0, a parabola, then a line
        z = x / softness + 0.5
        return softness * torch.where(z <= 0, torch.zeros_like(z), torch.where(z < 1, 0.5 * z * z, z - 0.5))

    rise = ramp_integral(b - lo) - ramp_integral(a - lo)  # the indicator of x > lo, smoothed
    fall = ramp_integral(hi - a) - ramp_integral(hi - b)  # ... of x < hi
    return ((rise + fall) / length - 1.0).clamp(0.0, 1.0)


def soft_bars(
    boxes: torch.Tensor, col_edges: torch.Tensor, row_edges: torch.Tensor, softness: float = 0.0
) -> torch.Tensor:
    """The area share of each pixel that axis-aligned bars cover.

    Args:
        boxes: ``(B, K, 4)`` bars ``(x0, x1, y0, y1)``, half-open ``[x0, x1) x [y0, y1)``, in the
            edges' units.
        col_edges: ``(W + 1,)`` column boundaries; row_edges: ``(H + 1,)`` row boundaries.
        softness: edge ramp width, as in `interval_coverage` (0: exact area).

    Returns:
        ``(B, K, H, W)`` in ``[0, 1]``: the product of the bars' column and row coverage.
        Differentiable in ``boxes``.
    """
    cx = interval_coverage(boxes[..., 0], boxes[..., 1], col_edges, softness)  # (B, K, W)
    cy = interval_coverage(boxes[..., 2], boxes[..., 3], row_edges, softness)  # (B, K, H)
    return cy[..., :, None] * cx[..., None, :]


def over(scene: torch.Tensor, layer: torch.Tensor, alpha: torch.Tensor, premultiplied: bool = False) -> torch.Tensor:
    """``layer`` with coverage ``alpha`` over ``scene`` (all broadcast together).

    Returns ``scene * (1 - alpha) + alpha * layer``, or ``scene * (1 - alpha) + layer`` when the
    layer is ``premultiplied`` by its alpha. Differentiable in all three.
    """
    if premultiplied:
        return scene * (1.0 - alpha) + layer
    return scene + alpha * (layer - scene)
