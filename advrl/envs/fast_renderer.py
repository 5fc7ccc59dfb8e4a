"""A fast, faithful 96x96 ``state_pixels`` renderer for gymnasium's CarRacing.

gymnasium draws a 1000x800 window with pygame (background, grass squares, road tiles and
red/white borders, the car), flips it vertically, draws the dashboard strip and the reward
digits, then area-averages it down to 96x96 with ``pygame.transform.smoothscale``: ~6 ms a
frame. `FastRenderer` draws the same scene straight at 96x96 with exact area coverage:

- Geometry: all polygons of a frame (road tiles, borders, grass, background, car) go world ->
  window (gymnasium's camera and zoom animation) -> output pixels in one vectorised pass, after a
  bounding-circle test has culled those off screen. Every polygon is a quad (the hull's octagon
  is cut into three), so one (n, 4, 2) array holds them all.
- Pixel conventions: pygame floors the vertices and fills pixels inclusively (gfxdraw adds an
  anti-aliased outline on top). Measured on rotated squares, the result is the exact polygon
  grown by about half a window pixel on each side, with no net shift; we grow every polygon by
  `DILATE_WINDOW_PX` in window space before mapping it, so edges land where gymnasium's do.
- Rasterisation (`rasterize`): exact signed-area coverage. Edges are cut into pieces that each
  lie in one pixel row; a piece adds its area to the pixels right of it. Written as a second
  difference along x, a piece touches only 3 cells at each end (quadratic B-spline weights), so
  one ``np.bincount`` and two ``cumsum`` give every layer's coverage for all polygons at once.
- Compositing, in gymnasium's painting order: background, grass, road (tiles and borders share
  edges, so one coverage plane holds them with their colour sums), then the car. The car's
  polygons overlap each other (stripes on wheels, hull over wheels) inside a few output pixels,
  so it is rasterised on a `CAR_SUPERSAMPLE`-times finer grid of its own bounding box,
  composited there, and box-averaged down.
- Quantisation: smoothscale's fixed-point averaging truncates twice, which turns a uniform
  colour v into v - 2; `_quantize` does the same.
- Dashboard: the black strip is exactly output rows 84..95; the indicator bars are integer
  pixel rectangles whose exact area coverage is separable (`_paint_rects`); the reward digits
  are rendered once per string with pygame's font at full resolution, as gymnasium does, over
  window columns 0..124 (exactly output columns 0..11), and smoothscaled.

Measured against gymnasium (tests/envs/test_fast_renderer_parity.py) the frames differ by well
under one grey level on average; ~95% of pixel values are identical.
"""

from __future__ import annotations

import math

import numpy as np
import pygame
from gymnasium.envs.box2d.car_dynamics import SIZE, WHEEL_R, WHEEL_W, WHEEL_WHITE
from gymnasium.envs.box2d.car_racing import (
    GRASS_DIM,
    PLAYFIELD,
    SCALE,
    STATE_H,
    STATE_W,
    WINDOW_H,
    WINDOW_W,
    ZOOM,
)

# --- geometry of the 1000x800 window and its 96x96 reduction -------------------------------------
SX = STATE_W / WINDOW_W  # output pixels per window pixel, x (0.096)
SY = STATE_H / WINDOW_H  # output pixels per window pixel, y (0.12)
CAR_WIN = (WINDOW_W / 2, WINDOW_H / 4)  # where the car sits in the (unflipped) window
DASH_TOP_WIN = WINDOW_H - 5 * WINDOW_H / 40.0  # 700: the dashboard strip starts here (flipped)
SCENE_H = round(DASH_TOP_WIN * SY)  # 84 output rows show the scene; rows 84..95 are the strip
DIGITS_W_WIN = 5 * WINDOW_W / 40.0  # 125: the digits own window columns 0..124 ...
DIGITS_W = round(DIGITS_W_WIN * SX)  # ... which are exactly output columns 0..11

SUPERSAMPLE = 4  # we draw on a surface this many times finer than the output, then average
GFX_GROWTH_WINDOW_PX = 0.5  # gfxdraw's fills grow a polygon by ~half a pixel (see docstring)
DRAW_GROWTH_WINDOW_PX = 0.4  # pygame.draw.polygon's fills, on average over edge directions
CULL_MARGIN_WIN = 4.0  # extra window pixels kept around the screen by the visibility test

# Car.draw's colours: black wheels, WHEEL_WHITE stripes, the hull int(0.8 * 255) red.
WHEEL_COLOR, STRIPE_COLOR, HULL_COLOR = (0, 0, 0), tuple(WHEEL_WHITE), (204, 0, 0)


# --- camera --------------------------------------------------------------------------------------
class Camera:
    """gymnasium's view: window = zoom * R(angle) (world - car) + (500, 200), angle = -hull.angle.

    Window coordinates are continuous and unflipped (pixel index i covers [i, i + 1)).
    """

    def __init__(self, env):
        hull = env.car.hull
        t = env.t
        self.zoom = z = 0.1 * SCALE * max(1 - t, 0) + ZOOM * SCALE * min(t, 1)
        angle = -hull.angle
        c, s = math.cos(angle), math.sin(angle)
        # pygame's Vector2.rotate_rad: (x c - y s, x s + y c); `m` acts on row vectors.
        self.m = np.array([[c * z, s * z], [-s * z, c * z]])
        px, py = hull.position
        self.offset = np.array(CAR_WIN) - np.array([px, py]) @ self.m

    def to_window(self, pts: np.ndarray) -> np.ndarray:
        """(..., 2) world -> (..., 2) window pixels."""
        return pts @ self.m + self.offset

    def visible(self, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """(n,) bool: which shapes, given by bounding circles (centres (n, 2), radii (n,)), show."""
        w = self.to_window(centres)
        r = radii * self.zoom + CULL_MARGIN_WIN
        y_lo = WINDOW_H - DASH_TOP_WIN  # window rows [0, 100) end up under the dashboard
        return (w[:, 0] > -r) & (w[:, 0] < WINDOW_W + r) & (w[:, 1] > y_lo - r) & (w[:, 1] < WINDOW_H + r)

    def sees_only_field(self) -> bool:
        """Whether the visible window lies inside the background field (no black beyond it)."""
        y_lo = WINDOW_H - DASH_TOP_WIN
        corners = np.array([[0.0, y_lo], [WINDOW_W, y_lo], [0.0, WINDOW_H], [WINDOW_W, WINDOW_H]])
        world = (corners - self.offset) @ np.linalg.inv(self.m)
        return bool(np.all(np.abs(world) < PLAYFIELD))


def to_output(win: np.ndarray) -> np.ndarray:
    """(..., 2) window pixels -> output pixels: flip (y -> 800 - y), then scale by 96/1000, 96/800."""
    out = win * (SX, -SY)
    out[..., 1] += STATE_H
    return out


def _area2(verts: np.ndarray) -> np.ndarray:
    """(n,) twice the signed areas of polygons (n, k, 2) (positive: counter-clockwise, y up)."""
    x, y = verts[..., 0], verts[..., 1]
    return np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)


def offset_edges(verts: np.ndarray, area2: np.ndarray, dist_fn) -> np.ndarray:
    """Move every edge of convex polygons (n, k, 2) outwards by its own distance.

    dist_fn(normals (n, k, 2)) -> (n, k): the outward distance of each edge given its unit outward
    normal. Each vertex moves to where its two offset edges meet; area2 (n,) is `_area2`.
    """
    e = np.roll(verts, -1, axis=1) - verts  # edge i: v_i -> v_{i+1}
    length = np.hypot(e[..., 0], e[..., 1])
    # Outward unit normals: (ey, -ex) for positive-area polygons, negated for the others.
    scale = np.where(area2 >= 0, 1.0, -1.0)[:, None] / np.maximum(length, 1e-12)
    n = np.stack([e[..., 1] * scale, -e[..., 0] * scale], axis=-1)
    d = dist_fn(n)
    a, b = np.roll(n, 1, axis=1), n  # normals of the edges before and after each vertex
    da, db = np.roll(d, 1, axis=1), d
    det = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    near_parallel = np.abs(det) < 1e-6
    det = np.where(near_parallel, 1.0, det)
    mx = np.where(near_parallel, 0.5 * (da * a[..., 0] + db * b[..., 0]), (da * b[..., 1] - db * a[..., 1]) / det)
    my = np.where(near_parallel, 0.5 * (da * a[..., 1] + db * b[..., 1]), (db * a[..., 0] - da * b[..., 0]) / det)
    return verts + np.stack([mx, my], axis=-1)


# --- scene geometry ------------------------------------------------------------------------------
def _grass_squares() -> np.ndarray:
    """(400, 4, 2) world vertices of gymnasium's grass patches."""
    g = GRASS_DIM
    out = [
        [(g * x + g, g * y), (g * x, g * y), (g * x, g * y + g), (g * x + g, g * y + g)]
        for x in range(-20, 20, 2)
        for y in range(-20, 20, 2)
    ]
    return np.array(out, dtype=np.float64)


GRASS = _grass_squares()
GRASS_CENTRES = GRASS.mean(axis=1)
GRASS_RADII = np.full(len(GRASS), GRASS_DIM * math.sqrt(0.5))
FIELD = np.array([[(PLAYFIELD, PLAYFIELD), (PLAYFIELD, -PLAYFIELD), (-PLAYFIELD, -PLAYFIELD), (-PLAYFIELD, PLAYFIELD)]])


def _as_quads(poly: np.ndarray) -> np.ndarray:
    """A convex polygon (k, 2), k = 4 or 8, as convex quads (m, 4, 2) that tile it."""
    if len(poly) == 4:
        return poly[None]
    if len(poly) == 8:
        return poly[[[0, 1, 2, 3], [0, 3, 4, 7], [4, 5, 6, 7]]]
    raise ValueError(f"unexpected {len(poly)}-gon in the car")


class TrackCache:
    """The road polygons of one track as arrays: vertices (n, 4, 2), bounding circles, colours.

    Tile colours are read live from `road_poly` for the polygons on screen (the contact listener
    recolours a visited tile in place, through the same array); border colours are fixed tuples.
    """

    def __init__(self, road_poly: list):
        self.road_poly = road_poly  # held, so the identity test in `matches` stays sound
        self.n = len(road_poly)
        verts = [[(p[0], p[1]) for p in poly] for poly, _ in road_poly]
        self.verts = np.array(verts, dtype=np.float64).reshape(-1, 4, 2)
        self.centres = self.verts.mean(axis=1)
        self.radii = np.linalg.norm(self.verts - self.centres[:, None], axis=2).max(axis=1)
        self.live = np.array([isinstance(c, np.ndarray) for _, c in road_poly], dtype=bool)
        self.colors = np.array([np.asarray(c, dtype=np.float64) for _, c in road_poly]).reshape(-1, 3)

    def matches(self, road_poly: list) -> bool:
        return road_poly is self.road_poly and len(road_poly) == self.n

    def colors_of(self, idx: np.ndarray) -> np.ndarray:
        """(len(idx), 3): the colours gymnasium draws polygons `idx` with (``int()`` of each value)."""
        cols = self.colors[idx]
        live = self.live[idx]
        if live.any():
            rp = self.road_poly
            cols[live] = [rp[i][1] for i in idx[live].tolist()]
        return np.trunc(cols)


class CarCache:
    """A car's fixture polygons in body coordinates (read once from its Box2D shapes), as quads."""

    def __init__(self, car):
        self.car = car
        self.wheels = list(car.wheels)
        self.wheel_local = np.stack([np.array(w.fixtures[0].shape.vertices, dtype=np.float64) for w in self.wheels])
        hull = [_as_quads(np.array(f.shape.vertices, dtype=np.float64)) for f in car.hull.fixtures]
        self.hull_local = np.concatenate(hull)  # (6, 4, 2)


def _wheel_stripe(phase: float):
    """The grey stripe (4, 2) Car.draw puts on a wheel, in wheel coordinates; None when hidden."""
    a1, a2 = phase, phase + 1.2
    s1, s2 = math.sin(a1), math.sin(a2)
    c1, c2 = math.cos(a1), math.cos(a2)
    if s1 > 0 and s2 > 0:
        return None
    if s1 > 0:
        c1 = math.copysign(1.0, c1) if c1 != 0 else 0.0
    if s2 > 0:
        c2 = math.copysign(1.0, c2) if c2 != 0 else 0.0
    w, r = WHEEL_W * SIZE, WHEEL_R * SIZE
    return [(-w, r * c1), (w, r * c1), (w, r * c2), (-w, r * c2)]


def _car_world(cc: CarCache):
    """The car's world quads (m, 4, 2) in drawing order (wheels, their stripes, the hull) and
    their colours as drawn (see `_biased`)."""
    locals_, angles, positions = [cc.wheel_local], [], []
    stripes = []
    for w in cc.wheels:
        a, p = w.angle, w.position
        angles.append(a)
        positions.append((p[0], p[1]))
        poly = _wheel_stripe(w.phase)
        if poly is not None:
            stripes.append((poly, a, (p[0], p[1])))
    if stripes:
        locals_.append(np.array([s[0] for s in stripes]))
        angles += [s[1] for s in stripes]
        positions += [s[2] for s in stripes]
    hull = cc.car.hull
    hp = hull.position
    n_hull = len(cc.hull_local)
    locals_.append(cc.hull_local)
    angles += [hull.angle] * n_hull
    positions += [(hp[0], hp[1])] * n_hull
    local = np.concatenate(locals_)
    a = np.array(angles)[:, None]
    c, s = np.cos(a), np.sin(a)
    pos = np.array(positions)
    x, y = local[..., 0], local[..., 1]
    world = np.stack([c * x - s * y + pos[:, :1], s * x + c * y + pos[:, 1:]], axis=-1)  # Box2D's transform * v
    colors = [_biased(WHEEL_COLOR)] * 4 + [_biased(STRIPE_COLOR)] * len(stripes) + [_biased(HULL_COLOR)] * n_hull
    return world, colors


# --- dashboard -----------------------------------------------------------------------------------
def _indicator_rects(env) -> list:
    """gymnasium's `_render_indicators` bars: [((x0, x1, y0, y1) inclusive window pixels, colour)]."""
    W, H = WINDOW_W, WINDOW_H
    s, h = W / 40.0, H / 40.0
    car = env.car
    rects = []

    def add(value, x_a, x_b, y_a, y_b, color):
        if abs(value) > 1e-4:
            # pygame.draw.polygon truncates the coordinates and fills both ends inclusively.
            x0, x1 = sorted((int(x_a), int(x_b)))
            y0, y1 = sorted((int(y_a), int(y_b)))
            x0, x1, y0, y1 = max(x0, 0), min(x1, W - 1), max(y0, 0), min(y1, H - 1)
            if x0 <= x1 and y0 <= y1:
                rects.append(((x0, x1, y0, y1), color))

    def vertical_ind(value, place, val, color):
        add(value, place * s, (place + 1) * s, H - (h + h * val), H - h, color)

    def horiz_ind(value, place, val, color):
        add(value, place * s, (place + val) * s, H - 4 * h, H - 2 * h, color)

    vx, vy = car.hull.linearVelocity
    true_speed = math.sqrt(vx * vx + vy * vy)
    vertical_ind(true_speed, 5, 0.02 * true_speed, (255, 255, 255))
    wheels = car.wheels
    for i, (place, color) in enumerate(((7, (0, 0, 255)), (8, (0, 0, 255)), (9, (51, 0, 255)), (10, (51, 0, 255)))):
        omega = wheels[i].omega
        vertical_ind(omega, place, 0.01 * omega, color)
    steer = wheels[0].joint.angle
    horiz_ind(steer, 20, -10.0 * steer, (0, 255, 0))
    yaw = car.hull.angularVelocity
    horiz_ind(yaw, 30, -0.8 * yaw, (255, 0, 0))
    return rects


def _disjoint_rects(rects: list) -> list:
    """Painter's order -> disjoint pieces: each rect minus the rects drawn after it.

    rects: [((x0, x1, y0, y1) inclusive, colour)]; returns [((x0, x1, y0, y1) half-open, colour)].
    """
    out = []
    for k, ((x0, x1, y0, y1), color) in enumerate(rects):
        pieces = [(x0, x1 + 1, y0, y1 + 1)]
        for (u0, u1, v0, v1), _ in rects[k + 1 :]:
            u1, v1 = u1 + 1, v1 + 1
            nxt = []
            for a0, a1, b0, b1 in pieces:
                if u0 >= a1 or u1 <= a0 or v0 >= b1 or v1 <= b0:
                    nxt.append((a0, a1, b0, b1))
                    continue
                if b0 < v0:
                    nxt.append((a0, a1, b0, v0))
                if v1 < b1:
                    nxt.append((a0, a1, v1, b1))
                mb0, mb1 = max(b0, v0), min(b1, v1)
                if a0 < u0:
                    nxt.append((a0, u0, mb0, mb1))
                if u1 < a1:
                    nxt.append((u1, a1, mb0, mb1))
            pieces = nxt
        out += [(p, color) for p in pieces]
    return out


_X_EDGES = np.arange(STATE_W + 1) / SX  # output pixel boundaries in window pixels
_Y_EDGES = np.arange(STATE_H + 1) / SY


def _coverage_1d(lo: np.ndarray, hi: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(p, n): fraction of each output pixel [edges[i], edges[i+1]) inside [lo[p], hi[p])."""
    a = np.maximum(edges[None, :-1], lo[:, None])
    b = np.minimum(edges[None, 1:], hi[:, None])
    return np.maximum(b - a, 0.0) / (edges[1] - edges[0])


def _paint_rects(img: np.ndarray, rects: list) -> None:
    """Paint gymnasium's indicator rects over the planar float image img (3, 96, 96), in place."""
    if not rects:
        return
    pieces = _disjoint_rects(rects)
    box = np.array([p for p, _ in pieces], dtype=np.float64)  # (p, 4): x0 x1 y0 y1
    col = np.array([c for _, c in pieces], dtype=np.float64)  # (p, 3)
    fx = _coverage_1d(box[:, 0], box[:, 1], _X_EDGES)  # (p, 96)
    fy = _coverage_1d(box[:, 2], box[:, 3], _Y_EDGES)  # (p, 96)
    rows = np.flatnonzero(fy.any(axis=0))
    r0, r1 = rows[0], rows[-1] + 1
    fy = fy[:, r0:r1]
    cov = fy.T @ fx  # pieces are disjoint: their coverages add up
    paint = np.einsum("pi,pc,pj->cij", fy, col, fx)
    block = img[:, r0:r1]
    block *= 1.0 - cov
    block += paint


# --- output --------------------------------------------------------------------------------------
def _quantize(img: np.ndarray) -> np.ndarray:
    """Planar float colours (3, 96, 96), exact area means -> (96, 96, 3) uint8 as smoothscale gives.

    A uniform colour v comes out of smoothscale as v - 2 (two fixed-point passes that each round
    down, with slightly short reciprocals); in-between values land between the neighbouring
    levels, and ceil(v) - 2 splits that difference.
    """
    q = np.ceil(img - 1e-6)
    q -= 2.0
    np.clip(q, 0.0, 255.0, out=q)
    return np.ascontiguousarray(q.transpose(1, 2, 0), dtype=np.uint8)


class FastRenderer:
    """Draws CarRacing's 96x96 ``state_pixels`` frame; caches per track, car, dashboard and text."""

    def __init__(self):
        self._hi = pygame.Surface((STATE_W * SUPERSAMPLE, SCENE_H * SUPERSAMPLE), depth=32)
        self._lo = pygame.Surface((STATE_W, SCENE_H), depth=32)
        self._track: TrackCache | None = None
        self._car: CarCache | None = None
        self._strips: dict[tuple, np.ndarray] = {}
        self._digits: dict[str, tuple[int, np.ndarray]] = {}
        self._font = None

    def render(self, env) -> np.ndarray:
        """A fresh (96, 96, 3) uint8 frame of `env` (a reset CarRacing), as gymnasium draws it."""
        if env.car is None:
            raise RuntimeError("render() called before reset()")
        if self._track is None or not self._track.matches(env.road_poly):
            self._track = TrackCache(env.road_poly)
        if self._car is None or self._car.car is not env.car:
            self._car = CarCache(env.car)
        out = np.empty((STATE_H, STATE_W, 3), dtype=np.uint8)
        out[:SCENE_H] = self._scene(env, Camera(env))
        rects = tuple(_indicator_rects(env))
        out[SCENE_H:] = self._strip(rects)
        if any(r[0][2] < DASH_TOP_WIN for r in rects):  # a bar that reaches above the strip
            _paint_rects_over_scene(out, rects)
        width, tile = self._digit_tile(f"{env.reward:04.0f}")
        out[SCENE_H:, :width] = tile
        return out

    # --- scene ---------------------------------------------------------------------------------
    def _scene(self, env, cam: Camera) -> np.ndarray:
        """(84, 96, 3) uint8: the scene rows (road, grass, car)."""
        track = self._track
        road_idx = np.flatnonzero(cam.visible(track.centres, track.radii))
        grass_idx = np.flatnonzero(cam.visible(GRASS_CENTRES, GRASS_RADII))
        only_field = cam.sees_only_field()
        car_world, car_colors = _car_world(self._car)
        bg = _biased(env.bg_color)

        groups = [GRASS[grass_idx], track.verts[road_idx], car_world]
        colors = [_biased(env.grass_color)] * len(grass_idx) + _biased_rows(track.colors_of(road_idx)) + car_colors
        n_gfx = len(grass_idx) + len(road_idx)  # drawn by gymnasium with gfxdraw, the car with draw.polygon
        if not only_field:
            groups.insert(0, FIELD)
            colors.insert(0, bg)
            n_gfx += 1
        polys = self._to_surface(cam.to_window(np.concatenate(groups)), n_gfx)

        hi = self._hi
        hi.fill((0, 0, 0) if not only_field else bg)
        draw_polygon = pygame.draw.polygon
        for pts, color in zip(polys, colors, strict=True):
            draw_polygon(hi, color, pts)
        pygame.transform.smoothscale(hi, (STATE_W, SCENE_H), self._lo)
        return np.frombuffer(pygame.image.tobytes(self._lo, "RGB"), dtype=np.uint8).reshape(SCENE_H, STATE_W, 3)

    @staticmethod
    def _to_surface(win: np.ndarray, n_gfx: int) -> list:
        """Window-pixel quads (n, 4, 2) -> vertex lists on the supersampled surface, edges moved so
        that pygame's fill there covers what gymnasium's fill covers in the window.

        The first n_gfx quads are gymnasium's gfxdraw polygons, the others its draw.polygon ones.
        """
        hi = to_output(win) * SUPERSAMPLE
        area2 = _area2(hi)
        grow = np.full((len(hi), 1), GFX_GROWTH_WINDOW_PX)
        grow[n_gfx:] = DRAW_GROWTH_WINDOW_PX

        def dist(n):
            # gymnasium's growth in window pixels, measured along each edge's normal in surface
            # pixels, minus the growth of pygame's own fill on the surface.
            return grow * np.hypot(n[..., 0] * (SUPERSAMPLE * SX), n[..., 1] * (SUPERSAMPLE * SY)) - DRAW_GROWTH_WINDOW_PX

        return offset_edges(hi, area2, dist).tolist()

    # --- dashboard -----------------------------------------------------------------------------
    def _strip(self, rects: tuple) -> np.ndarray:
        """(12, 96, 3) uint8: the black dashboard strip with the indicator bars (cached per bars)."""
        hit = self._strips.get(rects)
        if hit is None:
            img = np.zeros((3, STATE_H, STATE_W))
            _paint_rects(img, rects)
            hit = _quantize(img[:, SCENE_H:])
            if len(self._strips) >= 4096:
                self._strips.clear()
            self._strips[rects] = hit
        return hit

    def _digit_tile(self, text: str) -> tuple[int, np.ndarray]:
        """(output columns, (12, columns, 3) uint8): the reward digits on the black strip."""
        hit = self._digits.get(text)
        if hit is not None:
            return hit
        if not pygame.font.get_init():
            pygame.font.init()
        if self._font is None:
            self._font = pygame.font.Font(pygame.font.get_default_font(), 42)
        surf = self._font.render(text, True, (255, 255, 255), (0, 0, 0))
        rect = surf.get_rect()
        rect.center = (60, WINDOW_H - WINDOW_H * 2.5 / 40.0)
        # Window columns [0, 125) are exactly output columns [0, 12); a text too wide for them
        # (never 4 or 5 characters) takes more such blocks.
        blocks = max(1, math.ceil(rect.right / DIGITS_W_WIN))
        tile = pygame.Surface((round(DIGITS_W_WIN * blocks), round(WINDOW_H - DASH_TOP_WIN)), depth=32)
        tile.fill((0, 0, 0))
        tile.blit(surf, (rect.x, rect.y - round(DASH_TOP_WIN)))
        small = pygame.transform.smoothscale(tile, (DIGITS_W * blocks, STATE_H - SCENE_H))
        raw = pygame.image.tobytes(small, "RGB")
        arr = np.frombuffer(raw, dtype=np.uint8).reshape(STATE_H - SCENE_H, DIGITS_W * blocks, 3).copy()
        if len(self._digits) >= 4096:
            self._digits.clear()
        hit = (DIGITS_W * blocks, arr)
        self._digits[text] = hit
        return hit


def _biased(color) -> tuple:
    """An RGB colour as gymnasium draws it (``int()`` of each value), less smoothscale's bias of 2.

    smoothscale by an exact factor (our 4x surface) averages without rounding down, but
    gymnasium's 1000x800 -> 96x96 turns a uniform v into v - 2; drawing v - 2 reproduces it.
    """
    return tuple(max(int(c) - 2, 0) for c in color)


def _biased_rows(colors: np.ndarray) -> list:
    """(n, 3) colours (already int-valued) -> [biased colour] as `_biased`."""
    return np.maximum(colors - 2, 0).astype(int).tolist()


def _paint_rects_over_scene(out: np.ndarray, rects: tuple) -> None:
    """Rare: indicator bars long enough to reach the scene rows; paint them over out (96, 96, 3)."""
    img = out.transpose(2, 0, 1).astype(np.float64) + 2.0  # undo the bias, roughly
    img[:, SCENE_H:] = 0.0
    _paint_rects(img, rects)
    out[:] = _quantize(img)
