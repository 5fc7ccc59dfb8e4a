"""A top-down gray texture of a region of the track: the ground the differentiable renderer
(`advrl.envs.view_renderer`) samples through psi.

`GroundMap` holds a ``(H, W)`` texture in the agent's normalised gray (``luma / 128 - 1``, already
darkened as gymnasium's smoothscale darkens a uniform colour, by 2 levels), a coverage mask (the
texels that hold real ground) and the world -> texel map: texel ``(row, col)`` covers world
``x in x0 + [col, col+1) / texels_per_unit``, ``y in y0 + [row, row+1) / texels_per_unit``. It
is cropped to a world region (``(x0, y0, x1, y1)``; `region_around` gives one around a path and
the view's reach), so that it stays small: 8 texels per world unit over 150 x 150 units is 1.4
million texels.

Two sources:

- `GroundMap.rasterised`: the track's polygons as gymnasium draws them (the background field, the
  grass squares, the road tiles and their red / white borders, in its order and colours, each
  grown as its gfxdraw fill grows them at full zoom), rasterised with pygame on a surface 4 times
  finer than the texels and area-averaged down, exactly. Tile colours are read when the map is
  made (a visited tile turns ``road_color``: the map keeps what it read), or given.
- `GroundMap.learned`: the attacker's map, from the frames of recorded rollouts and the car
  states they were drawn at: each texel takes the mean of the ground pixels (not the car, not the
  dashboard) that contain its centre, over all frames; texels no frame saw are uncovered (and
  continue the nearest seen ground a little). It is the ground averaged over about a state
  pixel's footprint (every pixel is an area average), which a renderer need not filter again
  (`GroundMap.blur`).

`with_patch` lays a patch of flat gray cells on the texture at Phi (differentiable in the cells'
values), so the renderer draws it under the car and the dashboard by construction.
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
    STATE_H,
    STATE_W,
    SX,
    SY,
    WINDOW_H,
    world_to_pixel_affine,
)
from advrl.geometry.gray import GRAY_SCALE, GRAY_WEIGHTS
from advrl.geometry.patch import GYMNASIUM_FILL_GROW, drawn_patch
from advrl.geometry.view import cell_cover, paint_cells

__all__ = ["MapCoverageError", "GroundMap", "region_around", "VIEW_REACH", "PIXEL_FOOTPRINT", "RASTER_SUPERSAMPLE"]

# The farthest world point the scene rows show, from the car (the scene's top corners).
VIEW_REACH = math.hypot(CAR_WINDOW[0], WINDOW_H - CAR_WINDOW[1]) / FULL_ZOOM  # 48.2 units
# The side of a state pixel's footprint on the ground at full zoom (world units; 0.64 x 0.51, as a square)
PIXEL_FOOTPRINT = 1.0 / (FULL_ZOOM * math.sqrt(SX * SY))
RASTER_SUPERSAMPLE = 4  # `rasterised` draws on a surface this many times finer than the texels
_TILE = 2048  # surface pixels per side of one rasterised tile (bounded memory)
FILL_REACH = 2.0  # world units: how far `learned` continues the seen ground into the unseen
CELLS_CACHE = 64  # the Phis (and patch sizes) whose cell cover a map keeps
FULL_ZOOM_MIN_T = 1.0  # a frame at t < 1 s is zoomed out (gymnasium's animation): not ground at full zoom


class MapCoverageError(ValueError):
    """A ground map that does not cover what it is asked for (Phi, a state's view)."""


def region_around(points, reach: float = VIEW_REACH + 2.0) -> tuple[float, float, float, float]:
    """The world box ``(x0, y0, x1, y1)`` around ``points`` ``(N, 2)`` (or ``(N, >= 2)``: the first
    two columns, e.g. car states), ``reach`` world units wide on every side (default: the view's
    reach and a margin for the pixels' area)."""
    p = np.asarray(points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else points, dtype=np.float64)
    p = p.reshape(-1, p.shape[-1])[:, :2]
    if len(p) == 0 or not np.isfinite(p).all():
        raise ValueError(f"region_around needs finite world points (N, 2); got shape {p.shape}")
    lo, hi = p.min(0) - reach, p.max(0) + reach
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def _check_region(region, texels_per_unit) -> tuple[tuple[float, float, float, float], float]:
    try:
        x0, y0, x1, y1 = (float(v) for v in region)
    except (TypeError, ValueError):
        raise ValueError(f"region must be a world box (x0, y0, x1, y1); got {region!r}") from None
    if not all(math.isfinite(v) for v in (x0, y0, x1, y1)) or x1 <= x0 or y1 <= y0:
        raise ValueError(f"region must be a finite world box (x0, y0, x1, y1) with x1 > x0 and y1 > y0; got {region!r}")
    tpu = float(texels_per_unit)
    if not math.isfinite(tpu) or tpu <= 0:
        raise ValueError(f"texels_per_unit={texels_per_unit!r} must be a positive number (e.g. 8)")
    return (x0, y0, x1, y1), tpu


def _extend(texture: torch.Tensor, covered: torch.Tensor, steps: int) -> torch.Tensor:
    """``(H, W)`` texture, ``(H, W)`` bool -> the texture with its uncovered texels filled: for
    ``steps`` rounds, each uncovered texel next to covered (or filled) ones takes their mean (so the
    ground at a map's edge continues), the rest the mean of the covered texels."""
    if not bool(covered.any()):
        return torch.zeros_like(texture)
    known = covered.to(texture.dtype)[None, None]
    both = torch.cat([torch.where(covered, texture, torch.zeros_like(texture))[None, None], known], 1)  # sum, count
    for _ in range(steps):
        # 3 x 3 sums of (value, known), as shifted slices (cheaper than avg_pool2d on the CPU)
        p = F.pad(both, (1, 1, 1, 1))
        rows = p[..., :-2, :] + p[..., 1:-1, :] + p[..., 2:, :]
        near = rows[..., :-2] + rows[..., 1:-1] + rows[..., 2:]
        grown = (near[:, 1:] > 0) & (both[:, 1:] == 0)
        if not bool(grown.any()):
            break
        mean = near[:, :1] / near[:, 1:].clamp_min(1e-12)
        both = torch.where(grown, torch.cat([mean, torch.ones_like(mean)], 1), both)
    value, known = both[:, :1], both[:, 1:]
    rest = float(texture[covered].mean())
    return torch.where(known > 0, value, torch.full_like(value, rest))[0, 0]


def _fmt_box(lo, hi) -> str:
    return f"world x in [{lo[0]:.1f}, {hi[0]:.1f}], y in [{lo[1]:.1f}, {hi[1]:.1f}]"


class GroundMap:
    """A gray top-down texture of a world region, with its coverage (see the module docstring).

    Attributes:
        texture: ``(H, W)`` float32 tensor, normalised gray (may carry a gradient, `with_patch`).
        coverage: ``(H, W)`` bool tensor: texels that hold seen ground.
        origin: world ``(x0, y0)`` of texel ``(0, 0)``'s corner.
        texels_per_unit: texels per world unit.
        blur: world units: the area average the texture already holds (0 for `rasterised`; a
            state pixel's footprint for `learned`, whose texels are pixels' means), which a
            renderer's prefilter leaves out.
    """

    def __init__(self, texture: torch.Tensor, coverage: torch.Tensor, origin, texels_per_unit: float,
                 blur: float = 0.0):
        if texture.dim() != 2:
            raise ValueError(f"texture must have shape (H, W); got {tuple(texture.shape)}")
        if tuple(coverage.shape) != tuple(texture.shape):
            raise ValueError(f"coverage shape {tuple(coverage.shape)} differs from texture shape {tuple(texture.shape)}")
        self.texture = texture
        self.coverage = coverage.to(torch.bool)
        self.full = bool(self.coverage.all())  # every texel covered: only the texture's extent limits it
        self.origin = (float(origin[0]), float(origin[1]))
        self.texels_per_unit = float(texels_per_unit)
        self.blur = float(blur)
        self._trusted = None  # coverage eroded by a texel (`trusted`)
        self._cells: dict = {}  # Phi and patch size -> `cell_cover` and the painted texels' box

    # --- geometry ------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.texture.shape)

    @property
    def region(self) -> tuple[float, float, float, float]:
        """The world box ``(x0, y0, x1, y1)`` the texture spans."""
        h, w = self.shape
        x0, y0 = self.origin
        return x0, y0, x0 + w / self.texels_per_unit, y0 + h / self.texels_per_unit

    @property
    def world_to_texel(self) -> torch.Tensor:
        """``(3, 3)`` float64: world ``(x, y, 1)`` -> continuous texel ``(col, row, 1)``."""
        k = self.texels_per_unit
        x0, y0 = self.origin
        return torch.tensor([[k, 0.0, -k * x0], [0.0, k, -k * y0], [0.0, 0.0, 1.0]], dtype=torch.float64)

    def trusted(self) -> torch.Tensor:
        """``(H, W)`` float32: 1 where a point's bilinear sample reads only covered texels (the
        coverage shrunk by a texel), 0 elsewhere: what the renderer's coverage check samples at
        the pixels' centres. (A pixel's area may reach a little beyond: `learned` continues its
        edges for that.)"""
        if self._trusted is None:
            cov = self.coverage.to(torch.float32)[None, None]
            self._trusted = -F.max_pool2d(-F.pad(cov, (1, 1, 1, 1), value=0.0), 3, stride=1)[0, 0]
        return self._trusted

    # --- sources -------------------------------------------------------------------------------
    @classmethod
    def rasterised(cls, env, region, texels_per_unit: float = 8.0, road_colors=None) -> GroundMap:
        """The track's polygons as gymnasium draws them, over ``region`` (see the module docstring).

        Args:
            env: a reset CarRacing (``env.unwrapped`` is taken): its ``road_poly``, ``bg_color``,
                ``grass_color``.
            region: world box ``(x0, y0, x1, y1)`` (`region_around`).
            texels_per_unit: texture resolution (8: a texel is about 0.2 state pixels).
            road_colors: the road polygons' colours to draw, one per ``road_poly`` entry (e.g. those
                read at a window's start, before the car recoloured the tiles it visits); None:
                the env's current ones.
        """
        import pygame

        from advrl.envs.fast_renderer import DRAW_GROWTH_PX, GFX_GROWTH_PX, GRASS, _biased, mitres

        (x0, y0, x1, y1), tpu = _check_region(region, texels_per_unit)
        u = env.unwrapped
        if getattr(u, "road_poly", None) is None or getattr(u, "car", None) is None:
            raise ValueError("GroundMap.rasterised needs a reset CarRacing env (no track yet: call env.reset() first)")
        k = RASTER_SUPERSAMPLE
        per_unit = tpu * k  # surface pixels per world unit
        w_tex, h_tex = int(math.ceil((x1 - x0) * tpu)), int(math.ceil((y1 - y0) * tpu))
        # gymnasium's gfxdraw grows its fills by GFX_GROWTH_PX window pixels, draw.polygon ours by
        # DRAW_GROWTH_PX surface pixels: move each edge by the difference
        d = GFX_GROWTH_PX / FULL_ZOOM - DRAW_GROWTH_PX / per_unit
        b = 2000.0 / 6.0  # gymnasium's PLAYFIELD
        field = np.array([[(b, b), (b, -b), (-b, -b), (-b, b)]], dtype=np.float64)
        road = np.array([[(p[0], p[1]) for p in poly] for poly, _ in u.road_poly], dtype=np.float64).reshape(-1, 4, 2)
        if road_colors is None:
            road_colors = [color for _, color in u.road_poly]
        if len(road_colors) != len(u.road_poly):
            raise ValueError(f"road_colors has {len(road_colors)} colours; the track has {len(u.road_poly)} road polygons")
        polys = np.concatenate([field, GRASS, road])
        polys = polys + d * mitres(polys)
        colors = [_biased(u.bg_color)] + [_biased(u.grass_color)] * len(GRASS)
        colors += [_biased([int(c) for c in color]) for color in road_colors]
        lo, hi = polys.min(1), polys.max(1)  # (n, 2) bounding boxes
        surf_xy = (polys - np.array([x0, y0])) * per_unit  # (n, 4, 2) surface pixels of the whole region
        texture = np.empty((h_tex, w_tex), dtype=np.float32)
        tile_tex = _TILE // k
        surf = pygame.Surface((_TILE, _TILE), depth=32)
        weights = GRAY_WEIGHTS.astype(np.float32)
        for r0 in range(0, h_tex, tile_tex):
            for c0 in range(0, w_tex, tile_tex):
                rows, cols = min(tile_tex, h_tex - r0), min(tile_tex, w_tex - c0)
                wx0, wy0 = x0 + c0 / tpu, y0 + r0 / tpu
                wx1, wy1 = wx0 + cols / tpu, wy0 + rows / tpu
                shows = (hi[:, 0] >= wx0 - 1) & (lo[:, 0] <= wx1 + 1) & (hi[:, 1] >= wy0 - 1) & (lo[:, 1] <= wy1 + 1)
                surf.fill((0, 0, 0))  # beyond the field is black, as in gymnasium's window
                offset = np.array([c0 * k, r0 * k])
                for i in np.flatnonzero(shows):
                    pygame.draw.polygon(surf, colors[i], (surf_xy[i] - offset).tolist())
                rgb = pygame.surfarray.pixels3d(surf)[: cols * k, : rows * k]  # (x, y, 3)
                luma = (rgb[..., 0] * weights[0] + rgb[..., 1] * weights[1] + rgb[..., 2] * weights[2]).T
                del rgb  # unlocks the surface
                texture[r0:r0 + rows, c0:c0 + cols] = luma.reshape(rows, k, cols, k).mean(axis=(1, 3))
        gray = torch.from_numpy(texture / GRAY_SCALE - 1.0)
        return cls(gray, torch.ones(h_tex, w_tex, dtype=torch.bool), (x0, y0), tpu)

    @classmethod
    def learned(cls, frames, states, region, texels_per_unit: float = 8.0, ground=None) -> GroundMap:
        """The attacker's map: recorded frames back-projected to the world (module docstring).

        Args:
            frames: ``(N, 96, 96)`` agent frames in normalised gray, or ``(N, 96, 96, 3)`` uint8 RGB.
            states: ``(N, 8)`` the `advrl.envs.car_racing.CarState` each frame was drawn at
                (``CarState.FIELDS`` order: x, y, heading, vx, vy, yaw_rate, steer, t); frames at
                ``t < 1`` s (the zoom animation) are left out.
            region: world box ``(x0, y0, x1, y1)`` of the map.
            texels_per_unit: texture resolution.
            ground: ``(N, 96, 96)`` or ``(96, 96)`` weights of the ground pixels (0 where the car or
                the dashboard is drawn); None: the dashboard rows and the car at rest
                (`advrl.envs.fast_renderer.ego_car_occlusion`), grown by a pixel for the turned
                front wheels, are left out.

        Returns:
            The map; texels no ground pixel fell on are uncovered: they continue the nearest seen
            ground (up to `FILL_REACH` world units, then the mean gray), so that a view that
            reaches a little beyond what was seen (within the renderer's ``max_uncovered``) still
            draws plausible ground.
        """
        (x0, y0, x1, y1), tpu = _check_region(region, texels_per_unit)
        f = frames.detach().cpu().numpy() if isinstance(frames, torch.Tensor) else np.asarray(frames)
        if f.ndim == 4 and f.shape[1:] == (STATE_H, STATE_W, 3):
            f = (f.astype(np.float32) @ GRAY_WEIGHTS) / GRAY_SCALE - 1.0
        if f.ndim != 3 or f.shape[1:] != (STATE_H, STATE_W):
            raise ValueError(f"frames must be (N, 96, 96) gray or (N, 96, 96, 3) RGB; got shape {f.shape}")
        s = states.detach().cpu().numpy() if isinstance(states, torch.Tensor) else np.asarray(states)
        s = np.asarray(s, dtype=np.float64)
        if s.ndim != 2 or s.shape != (len(f), 8):
            raise ValueError(f"states must be (N, 8) CarState rows, one per frame ({len(f)}); got shape {s.shape}")
        if ground is None:
            from advrl.envs.fast_renderer import ego_car_occlusion

            occ = torch.from_numpy(ego_car_occlusion())[None, None]
            car = F.max_pool2d(occ, 3, stride=1, padding=1)[0, 0].numpy() > 0
            g = np.where(car, 0.0, 1.0)
            g[DASHBOARD_ROW:] = 0.0
            ground = np.broadcast_to(g, f.shape)
        g = np.asarray(ground.detach().cpu().numpy() if isinstance(ground, torch.Tensor) else ground, dtype=np.float64)
        g = np.broadcast_to(g, f.shape).copy()
        g[:, DASHBOARD_ROW:] = 0.0
        w_tex, h_tex = int(math.ceil((x1 - x0) * tpu)), int(math.ceil((y1 - y0) * tpu))
        total = np.zeros(h_tex * w_tex)
        weight = np.zeros(h_tex * w_tex)
        keep = s[:, 7] >= FULL_ZOOM_MIN_T - 1e-6
        affine = world_to_pixel_affine(s[:, :3])  # (N, 3, 3), full zoom
        corners = np.array([[0, 0, 1], [STATE_W, 0, 1], [0, DASHBOARD_ROW, 1], [STATE_W, DASHBOARD_ROW, 1]], float)
        hits: list = []  # per frame: (flat texel indices, their pixels' weights, the weights times gray)

        def flush() -> None:
            if hits:
                flat = np.concatenate([h[0] for h in hits])
                np.add(weight, np.bincount(flat, np.concatenate([h[1] for h in hits]), len(weight)), out=weight)
                np.add(total, np.bincount(flat, np.concatenate([h[2] for h in hits]), len(total)), out=total)
                hits.clear()

        for i in np.flatnonzero(keep):
            world = corners @ np.linalg.inv(affine[i]).T  # the view's corners in the world
            c_lo = max(int(math.floor((world[:, 0].min() - x0) * tpu)), 0)
            c_hi = min(int(math.ceil((world[:, 0].max() - x0) * tpu)), w_tex)
            r_lo = max(int(math.floor((world[:, 1].min() - y0) * tpu)), 0)
            r_hi = min(int(math.ceil((world[:, 1].max() - y0) * tpu)), h_tex)
            if c_hi <= c_lo or r_hi <= r_lo:
                continue
            cx = x0 + (np.arange(c_lo, c_hi) + 0.5) / tpu  # texel centres
            cy = y0 + (np.arange(r_lo, r_hi) + 0.5) / tpu
            a = affine[i]
            u = a[0, 0] * cx[None, :] + a[0, 1] * cy[:, None] + a[0, 2]  # (rows, cols) state pixels
            v = a[1, 0] * cx[None, :] + a[1, 1] * cy[:, None] + a[1, 2]
            inside = (u >= 0) & (u < STATE_W) & (v >= 0) & (v < DASHBOARD_ROW)
            pu, pv = u[inside].astype(np.int64), v[inside].astype(np.int64)  # >= 0: truncation is floor
            wgt = g[i, pv, pu]
            rr, cc = np.nonzero(inside)
            hits.append(((rr + r_lo) * w_tex + (cc + c_lo), wgt, wgt * f[i, pv, pu]))
            if len(hits) >= 16:
                flush()
        flush()
        covered = weight > 0
        texture = np.zeros(h_tex * w_tex)
        texture[covered] = total[covered] / weight[covered]
        covered = torch.from_numpy(covered.reshape(h_tex, w_tex))
        texture = _extend(torch.from_numpy(texture.reshape(h_tex, w_tex).astype(np.float32)), covered,
                          int(math.ceil(FILL_REACH * tpu)))
        return cls(texture, covered, (x0, y0), tpu, blur=PIXEL_FOOTPRINT)

    # --- the patch -----------------------------------------------------------------------------
    def with_patch(self, patch: torch.Tensor, phi) -> GroundMap:
        """This map with ``patch`` lying on the ground at ``phi``.

        Args:
            patch: ``(h, w)`` attack cells in normalised gray (a tensor; may require grad). Each
                cell is drawn as `advrl.geometry.patch.drawn_patch` has it (quantised to its
                printed level and darkened as smoothscale darkens, straight-through gradient).
            phi: ``(4, 2)`` world corners, in `advrl.envs.ground_patch`'s order (patch top-left,
                top-right, bottom-right, bottom-left).

        Returns:
            A new `GroundMap` sharing this one's geometry, its texture differentiable in
            ``patch``; the texels under the patch count as covered. Raises `MapCoverageError` if
            Phi leaves the map.
        """
        box, local = self.patch_window(patch, phi)
        texture = self.texture.clone()
        if box is not None:
            r0, r1, c0, c1 = box
            texture[r0:r1, c0:c1] = local
        coverage = self.coverage
        if not self.full and box is not None:
            texel = self._cells[self._cells_key(patch, phi)][0]
            coverage = coverage.clone()
            coverage.view(-1)[texel.to(coverage.device)] = True
        out = GroundMap(texture, coverage, self.origin, self.texels_per_unit, self.blur)
        out._cells = self._cells
        if coverage is self.coverage:
            out._trusted = self._trusted  # nothing newly covered: the same check mask
        return out

    @staticmethod
    def _cells_key(patch, phi) -> tuple:
        q = np.asarray(phi.detach().cpu().numpy() if isinstance(phi, torch.Tensor) else phi, dtype=np.float64)
        return q.tobytes(), tuple(torch.as_tensor(patch).squeeze().shape)

    def patch_window(self, patch: torch.Tensor, phi, pad: int = 0) -> tuple[tuple | None, torch.Tensor | None]:
        """The texture around the patch, painted (what `with_patch` changes, and no more).

        Args:
            patch, phi: as in `with_patch` (checked the same way).
            pad: texels of the texture kept around the painted ones (clipped at its edges).

        Returns:
            ``(box, window)``: ``box = (row0, row1, col0, col1)`` of the texture, and the
            ``(row1 - row0, col1 - col0)`` window of it with the cells painted, differentiable
            in ``patch``; ``(None, None)`` when no texel's centre lies under the patch.
        """
        if not isinstance(patch, torch.Tensor):
            patch = torch.as_tensor(np.asarray(patch, dtype=np.float32))
        values = patch.squeeze()
        if values.dim() != 2:
            raise ValueError(f"patch must be a 2-D gray image (h, w); got shape {tuple(patch.shape)}")
        q = np.asarray(phi.detach().cpu().numpy() if isinstance(phi, torch.Tensor) else phi, dtype=np.float64)
        if q.shape != (4, 2) or not np.isfinite(q).all():
            raise ValueError(f"phi must be 4 finite world corners (4, 2); got shape {q.shape}")
        self.check_covers_phi(q)
        key = self._cells_key(values, q)
        cached = self._cells.get(key)
        if cached is None:
            grow = GYMNASIUM_FILL_GROW / FULL_ZOOM  # gymnasium's fill grows each cell by this (world)
            texel, cell, weight = cell_cover(q, tuple(values.shape), self.world_to_texel, self.shape, grow)
            box = None
            if len(texel):
                w = self.shape[1]
                rows, cols = texel // w, texel % w
                box = (int(rows.min()), int(rows.max()) + 1, int(cols.min()), int(cols.max()) + 1)
            if len(self._cells) >= CELLS_CACHE:  # attack.eot places the patch afresh every iteration: keep the latest
                self._cells.pop(next(iter(self._cells)))
            cached = self._cells[key] = (texel, cell, weight, box)
        texel, cell, weight, box = cached
        if box is None:
            return None, None
        h, w = self.shape
        r0, r1 = max(box[0] - pad, 0), min(box[1] + pad, h)
        c0, c1 = max(box[2] - pad, 0), min(box[3] + pad, w)
        # the cells' texels, re-indexed in the window
        local = (texel // w - r0) * (c1 - c0) + (texel % w - c0)
        window = self.texture[r0:r1, c0:c1]
        painted = paint_cells(window, local, cell, weight, drawn_patch(values.to(self.texture.dtype)))
        return (r0, r1, c0, c1), painted

    def painted_share(self, patch, phi) -> torch.Tensor:
        """``(H, W)`` float64: the share of each texel the patch's cells at ``phi`` cover (`patch_window`
        places them; call it first)."""
        values = torch.as_tensor(patch).squeeze()
        texel, _, weight, _ = self._cells[self._cells_key(values, phi)]
        h, w = self.shape
        return torch.zeros(h * w, dtype=torch.float64).index_add_(0, texel, weight).view(h, w)

    # --- checks --------------------------------------------------------------------------------
    def check_covers_phi(self, phi) -> None:
        """Raise `MapCoverageError` (one line) unless the map's texture holds all of Phi."""
        q = np.asarray(phi, dtype=np.float64).reshape(4, 2)
        x0, y0, x1, y1 = self.region
        margin = 1.0 / self.texels_per_unit
        lo, hi = q.min(0), q.max(0)
        if lo[0] < x0 + margin or lo[1] < y0 + margin or hi[0] > x1 - margin or hi[1] > y1 - margin:
            raise MapCoverageError(
                f"the ground map ({_fmt_box((x0, y0), (x1, y1))}) does not cover Phi ({_fmt_box(lo, hi)}): "
                "widen the map's region (or collect rollouts over it)"
            )

    def uncovered(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Which world points read uncovered ground.

        Args:
            points: ``(B, N, 2)`` world points (state pixel centres).

        Returns:
            ``(bad, inside)``: ``(B, N)`` bool, the points whose pixel would read an uncovered texel
            (the `trusted` mask, bilinear, below one half), and ``(B, N)`` bool, the points inside
            the texture at all.
        """
        with torch.no_grad():
            p = points.detach().to(torch.float64)
            m = self.world_to_texel.to(p.device)
            texel = p @ m[:2, :2].T + m[:2, 2]
            h, w = self.shape
            norm = torch.stack([2 * texel[..., 0] / w - 1, 2 * texel[..., 1] / h - 1], -1).to(torch.float32)
            val = F.grid_sample(self.trusted()[None, None], norm.reshape(1, 1, -1, 2), mode="bilinear",
                                padding_mode="zeros", align_corners=False).reshape(p.shape[:2])
            inside = (norm.abs() < 1.0).all(-1)
            return val < 0.5, inside
