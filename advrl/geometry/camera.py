"""The CarRacing camera: world coordinates -> pixel coordinates of the 96x96 state (psi's camera).

Gymnasium's ``CarRacing._render`` draws every world polygon on a ``WINDOW_W x WINDOW_H``
(1000x800) pygame surface at

    w = zoom * R(a) (p - c) + (WINDOW_W / 2, WINDOW_H / 4),    a = -hull.angle,

where ``c`` is the car (hull) position and ``R(a)`` the counter-clockwise rotation of pygame's
``Vector2.rotate_rad``; it then flips the surface vertically (window row ``y -> WINDOW_H - y``)
and smooth-scales (area-averages) it to ``STATE_W x STATE_H`` (96x96). The zoom is animated over
the first simulated second: ``zoom = 0.1*SCALE*max(1 - t, 0) + ZOOM*SCALE*min(t, 1)``
(16.2 once ``t >= 1``), with ``t`` = ``env.t``, incremented before the frame is drawn.

Pixel convention (used by every function of `advrl.geometry`)
-------------------------------------------------------------
Continuous pixel coordinates ``(u, v)``: ``u`` along columns (x, to the right), ``v`` along rows
(y, downwards), origin at the top-left *corner* of the image, and pixel ``(row j, column i)``
covers ``[i, i+1) x [j, j+1)``, so its centre is ``(i + 0.5, j + 0.5)`` and the whole state is
``[0, 96] x [0, 96]``. In this convention

    u = w_x * STATE_W / WINDOW_W,    v = (WINDOW_H - w_y) * STATE_H / WINDOW_H,

which is exactly where the smooth-scale puts a window point (each state pixel averages the
``[i*1000/96, (i+1)*1000/96)`` window columns). A world polygon mapped through `world_to_pixel`
therefore covers a state pixel by the fraction of its area that gymnasium shades (gymnasium's
rasteriser draws every polygon about half a window pixel larger on each side, ~0.05 state px;
`advrl.geometry.patch` can reproduce that, ``grow_window_px``). The car's
centre is at ``(u, v) = (48, 72)``. (kornia uses pixel centres at integers: subtract 0.5, see
`advrl.geometry.patch`.)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from gymnasium.envs.box2d.car_racing import SCALE, STATE_H, STATE_W, WINDOW_H, WINDOW_W, ZOOM

if TYPE_CHECKING:
    import torch

# This module is the one home of gymnasium's camera: the renderers (`advrl.envs.fast_renderer`,
# `advrl.envs.ground_patch`) import it for the zoom and the window geometry, so it imports only
# NumPy and gymnasium's constants at the top; torch is imported inside the functions that take
# tensors (a renderer process never pays for it).

__all__ = [
    "STATE_H",
    "STATE_W",
    "WINDOW_H",
    "WINDOW_W",
    "SCALE",
    "ZOOM",
    "FULL_ZOOM",
    "SX",
    "SY",
    "CAR_WINDOW",
    "CAR_PIXEL",
    "DASHBOARD_TOP_WINDOW",
    "DASHBOARD_ROW",
    "camera_zoom",
    "world_to_pixel",
    "pixel_to_world",
    "world_to_pixel_affine",
]

FULL_ZOOM = ZOOM * SCALE  # 16.2: the zoom once t >= 1 s
SX = STATE_W / WINDOW_W  # window px -> state px, columns (0.096)
SY = STATE_H / WINDOW_H  # window px -> state px, rows (0.12)
# Where the car sits in the window before the flip (gymnasium's translation of the camera).
CAR_WINDOW = (WINDOW_W / 2, WINDOW_H / 4)
CAR_PIXEL = (CAR_WINDOW[0] * SX, (WINDOW_H - CAR_WINDOW[1]) * SY)  # (48.0, 72.0)
# gymnasium's dashboard strip (`render_indicators`: 5 of 40ths of the window's height) covers
# window rows 700..799 after the flip, which are exactly the state's rows 84..95.
DASHBOARD_TOP_WINDOW = WINDOW_H - 5 * WINDOW_H / 40.0  # 700.0
DASHBOARD_ROW = round(DASHBOARD_TOP_WINDOW * SY)  # 84: state rows >= 84 are the dashboard


def camera_zoom(t):
    """Gymnasium's animated zoom at simulated time ``t`` (seconds): the one definition, used by
    psi, the patch placement and the fast renderer.

    Args:
        t: tensor or NumPy array of any shape ``(*)``, a Python number, or None (= full zoom).

    Returns:
        ``zoom`` with the shape of ``t`` (a tensor for a tensor, an array for an array, a float otherwise):
        ``0.1*SCALE*max(1 - t, 0) + ZOOM*SCALE*min(t, 1)``; ``FULL_ZOOM`` (16.2) for ``t >= 1``
        or ``t is None``. Differentiable in ``t`` (almost everywhere).
    """
    if t is None:
        return FULL_ZOOM
    if isinstance(t, np.ndarray):
        return 0.1 * SCALE * np.clip(1.0 - t, 0.0, None) + FULL_ZOOM * np.clip(t, None, 1.0)
    if not hasattr(t, "clamp"):  # a number (a torch tensor has .clamp)
        t = float(t)
        return 0.1 * SCALE * max(1.0 - t, 0.0) + FULL_ZOOM * min(t, 1.0)
    return 0.1 * SCALE * (1.0 - t).clamp(min=0.0) + FULL_ZOOM * t.clamp(max=1.0)


def _zoom_tensor(t, batch: int, like: torch.Tensor) -> torch.Tensor:
    """The zoom as a ``(B,)`` tensor on ``like``'s device and dtype."""
    import torch

    if t is None:
        return torch.full((batch,), FULL_ZOOM, device=like.device, dtype=like.dtype)
    if not isinstance(t, torch.Tensor):
        t = torch.as_tensor(t, dtype=like.dtype, device=like.device)
    t = t.to(device=like.device, dtype=like.dtype)
    if t.dim() == 0:
        t = t.expand(batch)
    if t.shape != (batch,):
        raise ValueError(
            f"t must be a scalar or have shape ({batch},) to match pose (B, 3); got {tuple(t.shape)}"
        )
    return camera_zoom(t)


def _check_pose(pose: torch.Tensor) -> torch.Tensor:
    import torch

    if not isinstance(pose, torch.Tensor):
        raise TypeError(f"pose must be a torch.Tensor of shape (B, 3); got {type(pose).__name__}")
    if pose.dim() == 1 and pose.shape[0] == 3:
        pose = pose[None]
    if pose.dim() != 2 or pose.shape[-1] != 3:
        raise ValueError(f"pose must have shape (B, 3) = (x, y, heading); got {tuple(pose.shape)}")
    return pose


def _check_points(points: torch.Tensor, batch: int, name: str) -> torch.Tensor:
    import torch

    if not isinstance(points, torch.Tensor):
        raise TypeError(
            f"{name} must be a torch.Tensor of shape (B, N, 2) or (N, 2); got {type(points).__name__}"
        )
    if points.dim() == 2 and points.shape[-1] == 2:
        points = points[None].expand(batch, -1, -1)
    if points.dim() != 3 or points.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (B, N, 2) or (N, 2); got {tuple(points.shape)}")
    if points.shape[0] != batch:
        if points.shape[0] == 1:
            points = points.expand(batch, -1, -1)
        else:
            raise ValueError(f"{name} has batch size {points.shape[0]} but pose has batch size {batch}")
    return points


def _promote(points: torch.Tensor, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    import torch

    dtype = torch.promote_types(points.dtype, pose.dtype)
    if not dtype.is_floating_point:
        dtype = torch.get_default_dtype()
    return points.to(device=pose.device, dtype=dtype), pose.to(dtype=dtype)


def world_to_pixel(
    points: torch.Tensor, pose: torch.Tensor, t: torch.Tensor | float | None = None
) -> torch.Tensor:
    """Project world points into the 96x96 state of a car at ``pose`` (gymnasium's camera).

    Args:
        points: ``(B, N, 2)`` or ``(N, 2)`` world ``(x, y)`` (a ``(N, 2)`` or ``(1, N, 2)`` tensor is
            shared by every pose).
        pose: ``(B, 3)`` car pose ``(x, y, heading)`` with ``heading = hull.angle`` (radians,
            0 = facing world +y), as in ``CarRacingEnv.car_state()``; ``(3,)`` is read as ``(1, 3)``.
        t: simulated time in seconds, ``(B,)`` or a scalar, for the zoom animation of the first
            second; ``None`` (or ``t >= 1``) means full zoom 16.2.

    Returns:
        ``(B, N, 2)`` continuous pixel coordinates ``(u, v)`` = (column, row), pixel ``(j, i)``
        covering ``[i, i+1) x [j, j+1)`` (see the module docstring); the car is at ``(48, 72)``.
        Differentiable in ``points``, ``pose`` and ``t``.
    """
    import torch

    pose = _check_pose(pose)
    batch = pose.shape[0]
    points = _check_points(points, batch, "points")
    points, pose = _promote(points, pose)
    zoom = _zoom_tensor(t, batch, pose)[:, None]  # (B, 1)
    dx = points[..., 0] - pose[:, 0:1]  # (B, N)
    dy = points[..., 1] - pose[:, 1:2]
    a = -pose[:, 2:3]  # the camera angle
    cos_a, sin_a = torch.cos(a), torch.sin(a)
    wx = zoom * (dx * cos_a - dy * sin_a) + CAR_WINDOW[0]  # window, before the flip
    wy = zoom * (dx * sin_a + dy * cos_a) + CAR_WINDOW[1]
    u = wx * SX
    v = (WINDOW_H - wy) * SY
    return torch.stack([u, v], dim=-1)


def pixel_to_world(
    pixels: torch.Tensor, pose: torch.Tensor, t: torch.Tensor | float | None = None
) -> torch.Tensor:
    """Inverse of `world_to_pixel`: continuous state pixels back to world ``(x, y)``.

    Args:
        pixels: ``(B, N, 2)`` or ``(N, 2)`` continuous ``(u, v)`` pixel coordinates.
        pose: ``(B, 3)`` car pose ``(x, y, heading)``.
        t: ``(B,)``, scalar or None, as in `world_to_pixel`.

    Returns:
        ``(B, N, 2)`` world ``(x, y)``.
    """
    import torch

    pose = _check_pose(pose)
    batch = pose.shape[0]
    pixels = _check_points(pixels, batch, "pixels")
    pixels, pose = _promote(pixels, pose)
    zoom = _zoom_tensor(t, batch, pose)[:, None]
    rx = (pixels[..., 0] / SX - CAR_WINDOW[0]) / zoom  # = R(a) (p - c)
    ry = (WINDOW_H - pixels[..., 1] / SY - CAR_WINDOW[1]) / zoom
    a = -pose[:, 2:3]
    cos_a, sin_a = torch.cos(a), torch.sin(a)
    dx = rx * cos_a + ry * sin_a  # R(-a)
    dy = -rx * sin_a + ry * cos_a
    return torch.stack([dx + pose[:, 0:1], dy + pose[:, 1:2]], dim=-1)


def world_to_pixel_affine(pose: np.ndarray, t: np.ndarray | float | None = None) -> np.ndarray:
    """`world_to_pixel` as ``(N, 3, 3)`` homogeneous affine matrices, in NumPy float64 (no gradient).

    Args:
        pose: ``(N, 3)`` car poses ``(x, y, heading)``.
        t: ``(N,)``, a scalar or None: the simulated time (zoom animation), as in `world_to_pixel`.

    Returns:
        ``A`` with ``A @ (x, y, 1) = (u, v, 1)``: the same map as `world_to_pixel` (tested), for
        the hot loop, which places the patch one frame at a time where torch's per-op cost
        outweighs the arithmetic.
    """
    pose = np.asarray(pose, dtype=np.float64).reshape(-1, 3)
    n = pose.shape[0]
    zoom = np.full(n, FULL_ZOOM) if t is None else camera_zoom(np.broadcast_to(np.asarray(t, np.float64), (n,)))
    c, s = np.cos(-pose[:, 2]), np.sin(-pose[:, 2])
    px, py = pose[:, 0], pose[:, 1]
    a = np.zeros((n, 3, 3))
    # u = SX (zoom (c dx - s dy) + W/2),  v = SY (H - zoom (s dx + c dy) - H/4),  d = p - car
    a[:, 0, 0], a[:, 0, 1] = SX * zoom * c, -SX * zoom * s
    a[:, 0, 2] = SX * (CAR_WINDOW[0] - zoom * (c * px - s * py))
    a[:, 1, 0], a[:, 1, 1] = -SY * zoom * s, -SY * zoom * c
    a[:, 1, 2] = SY * (WINDOW_H - CAR_WINDOW[1] + zoom * (s * px + c * py))
    a[:, 2, 2] = 1.0
    return a
