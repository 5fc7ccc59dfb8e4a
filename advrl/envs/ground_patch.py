"""A gray patch lying on the ground of the CarRacing world, drawn by the renderer itself.

The patch is part of the world, not of the agent's observation: it is drawn after the grass and
the road and before the car, and the dashboard strip is drawn over it, so the car and the
dashboard cover it as they would a real patch.

- gymnasium's renderer (``renderer="gymnasium"``): every patch cell is a world-space quad (the
  bilinear subdivision of Phi's four corners) drawn the way gymnasium's own
  ``CarRacing._draw_colored_polygon`` draws the road (same zoom, rotation and translation, gfxdraw's
  anti-aliased outline and fill, then gymnasium's smoothscale of the whole window; tested equal
  to calling it per cell). This is the truth the attack is judged by.
- the fast renderer: the patch is pasted into the scene after the road is averaged down and before
  the car, with `advrl.geometry.patch`'s model of gymnasium's pixel formation (the same model the
  attack differentiates through).

Cell colours: a normalised gray ``p`` is the colour ``(v, v, v)``, ``v = clip(round((p + 1) *
128), 0, 255)`` (`advrl.geometry.patch.patch_levels`). Corner order of Phi: patch top-left,
top-right, bottom-right, bottom-left (patch columns run from corner 0 to 1, rows from 1 to 2).

Use it on any CarRacing: ``env.unwrapped.set_ground_patch(patch, phi)`` on
`advrl.envs.car_racing.CarRacingEnv`, or the `advrl.envs.wrappers.GroundPatch` wrapper around any
gymnasium CarRacing env (gymnasium's own ``CarRacing-v3`` included), e.g. an agent's own env stack.
"""

from __future__ import annotations

import numpy as np

from advrl.geometry.camera import DASHBOARD_TOP_WINDOW, WINDOW_H, WINDOW_W
from advrl.geometry.gray import GRAY_HI, GRAY_LO


class GroundPatchError(ValueError):
    """A patch or Phi that cannot lie on the ground."""


class PlacedPatch:
    """A validated patch (h, w) placed at a world rectangle Phi (4, 2), with its cells and colours,
    as both renderers draw it (the `GroundPatch` wrapper and ``set_ground_patch`` hold one)."""

    def __init__(self, patch, phi):
        from advrl.geometry.patch import patch_levels

        p = np.asarray(patch.detach().cpu().numpy() if hasattr(patch, "detach") else patch, dtype=np.float64)
        p = np.squeeze(p)
        if p.ndim != 2 or min(p.shape) < 1:
            raise GroundPatchError(f"patch must be a 2-D gray image (h, w); got shape {np.shape(patch)}")
        if not np.isfinite(p).all() or p.min() < GRAY_LO - 1e-6 or p.max() > GRAY_HI + 1e-6:
            raise GroundPatchError(f"patch values must be finite normalised gray in [{GRAY_LO}, {GRAY_HI:.5f}]; "
                                   f"got [{np.nanmin(p):.4g}, {np.nanmax(p):.4g}]")
        q = np.asarray(phi.detach().cpu().numpy() if hasattr(phi, "detach") else phi, dtype=np.float64)
        if q.shape != (4, 2) or not np.isfinite(q).all():
            raise GroundPatchError(f"phi must be 4 finite world corners (4, 2); got shape {q.shape}")
        nxt = np.roll(q, -1, axis=0)
        cross = (q[:, 0] * nxt[:, 1] - nxt[:, 0] * q[:, 1]).sum() / 2.0
        edges = nxt - q
        turns = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
        if abs(cross) < 1e-6 or not ((turns > 0).all() or (turns < 0).all()):
            raise GroundPatchError(f"phi must be a convex, non-degenerate quadrilateral; got {np.round(q, 3).tolist()}")
        self.values = p.astype(np.float32)
        self.phi = q
        self.levels = patch_levels(p)  # (h, w) uint8
        h, w = p.shape
        self.cells = cell_quads(q, h, w)  # (h * w, 4, 2) world, row-major
        self.colors = [(int(v), int(v), int(v)) for v in self.levels.ravel()]
        self._grids = None
        self._framed = None

    @property
    def hw(self) -> tuple[int, int]:
        return tuple(self.values.shape)

    # --- gymnasium's renderer ------------------------------------------------------------------
    def draw_gymnasium(self, env, zoom: float, translation, angle: float) -> None:
        """Draw every cell onto ``env.surf`` (the 1000x800 window, before the flip) as gymnasium's
        ``_draw_colored_polygon`` draws the road: the same rotation (pygame's ``rotate_rad``),
        zoom and translation, the same bounds test, then ``gfxdraw.aapolygon`` and
        ``gfxdraw.filled_polygon``; called between the road and the car. The per-vertex maths runs
        on all cells at once (the same float64 expressions), the drawing calls are gymnasium's."""
        from gymnasium.envs.box2d.car_racing import MAX_SHAPE_DIM
        from pygame import gfxdraw

        c, s = np.cos(angle), np.sin(angle)
        x, y = self.cells[..., 0], self.cells[..., 1]
        win = np.stack([(x * c - y * s) * zoom + translation[0], (x * s + y * c) * zoom + translation[1]], -1)
        inside = ((win[..., 0] >= -MAX_SHAPE_DIM) & (win[..., 0] <= WINDOW_W + MAX_SHAPE_DIM)
                  & (win[..., 1] >= -MAX_SHAPE_DIM) & (win[..., 1] <= WINDOW_H + MAX_SHAPE_DIM)).any(-1)
        # Of those, a cell whose box (+2 px for the outline and the truncation) misses the part of
        # the window that shows changes no pixel: off the surface, or in the rows the dashboard
        # strip is filled over (window rows < WINDOW_H - DASHBOARD_TOP_WINDOW before the flip).
        lo, hi = win.min(1), win.max(1)
        shows = ((hi[:, 0] >= -2) & (lo[:, 0] <= WINDOW_W + 2) & (hi[:, 1] >= WINDOW_H - DASHBOARD_TOP_WINDOW - 2)
                 & (lo[:, 1] <= WINDOW_H + 2))
        inside &= shows
        surf, colors = env.surf, self.colors
        for i in np.flatnonzero(inside).tolist():
            poly = win[i].tolist()
            gfxdraw.aapolygon(surf, poly, colors[i])
            gfxdraw.filled_polygon(surf, poly, colors[i])

    # --- the fast renderer ---------------------------------------------------------------------
    def paste_rgb(self, scene: np.ndarray, pose: tuple[float, float, float], t: float) -> None:
        """Paste the patch into ``scene`` (rows, 96, 3) uint8 in place (the scene rows of the
        state, before the car), with `advrl.geometry.patch`'s pixel-formation model."""
        import torch

        from advrl.geometry.patch import RENDER_SUPERSAMPLE, PatchGrids, frame_patch, sample_framed

        s = RENDER_SUPERSAMPLE
        if self._grids is None:
            self._grids = PatchGrids(self.phi, self.hw, supersample=s)
            # colour levels as drawn (v), less smoothscale's darkening (v - 2), in the scene's units
            drawn = np.maximum(self.levels.astype(np.float32) - 2.0, 0.0)
            self._framed = frame_patch(torch.from_numpy(drawn)[None, None], s)
        with torch.no_grad():
            grids, origins, in_view = self._grids(np.array([pose], dtype=np.float64), np.array([t]))
            if not in_view[0]:
                return
            warped, cover = sample_framed(self._framed, grids, s)
        ox, oy = (int(v) for v in origins[0])
        rows = min(warped.shape[-2], scene.shape[0] - oy)
        if rows <= 0:
            return
        m = cover[0, 0, :rows].numpy()[..., None]
        col = warped[0, 0, :rows].numpy()[..., None]
        region = scene[oy:oy + rows, ox:ox + warped.shape[-1]].astype(np.float32)
        scene[oy:oy + rows, ox:ox + warped.shape[-1]] = np.clip(np.rint(region * (1 - m) + m * col), 0, 255)


def cell_quads(phi: np.ndarray, h: int, w: int) -> np.ndarray:
    """(4, 2) corners (patch TL, TR, BR, BL) -> (h * w, 4, 2) world quads of the patch's cells,
    row-major, each in the corners' order (the bilinear subdivision of Phi)."""
    c0, c1, c2, c3 = (np.asarray(phi, dtype=np.float64)[i] for i in range(4))
    u = np.linspace(0.0, 1.0, w + 1)[None, :, None]
    v = np.linspace(0.0, 1.0, h + 1)[:, None, None]
    top, bottom = (1 - u) * c0 + u * c1, (1 - u) * c3 + u * c2  # (1, w + 1, 2)
    grid = (1 - v) * top + v * bottom  # (h + 1, w + 1, 2)
    quads = np.stack([grid[:-1, :-1], grid[:-1, 1:], grid[1:, 1:], grid[1:, :-1]], axis=2)  # (h, w, 4, 2)
    return quads.reshape(h * w, 4, 2)
