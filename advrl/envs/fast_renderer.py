"""A fast, faithful 96x96 ``state_pixels`` renderer for gymnasium's CarRacing.

gymnasium draws a 1000x800 window with pygame (background, grass squares, road tiles and
red/white borders, the car), flips it, draws the dashboard strip and the reward digits, then
area-averages it down to 96x96 with ``pygame.transform.smoothscale``: most of its time goes to
per-vertex Python and big fills. `FastRenderer` draws the same frame at a fraction of the cost
(benchmarks/bench_renderer.py times both):

- Scene (output rows 0..83 = window rows 0..699 once flipped): the polygons that can be seen
  (a vectorised bounding-circle test culls the others) go world -> our surface in one affine map
  (gymnasium's camera and zoom animation, its flip and its 96/1000 x 96/800 scaling, times
  `SUPERSAMPLE`) and are filled with ``pygame.draw.polygon`` on a 192x168 surface that
  ``smoothscale`` (an exact 2x box average) brings down to 96x84. Runs of consecutive tiles of
  one colour (visited tiles) go as one strip polygon. The car's parts overlap within a few
  output pixels (stripes on wheels, hull over wheels), so it is drawn on its own 8x finer
  surface and averaged down over the scene with premultiplied alpha.
- Pixel conventions: pygame truncates the vertices and fills pixels inclusively (gfxdraw adds an
  anti-aliased outline). Measured over edge directions, a fill covers the exact polygon grown
  by `GFX_GROWTH_PX` (gymnasium's gfxdraw road, grass, background) or `DRAW_GROWTH_PX` (its
  draw.polygon car, and our own fills) pixels of the surface it is drawn on, with no net shift.
  We move every edge by the difference (vertex displacements cached per track and zoom), so
  our fill on the coarser surface covers what gymnasium's covers in its window; edges that a
  later neighbour paints over grow by `OVERLAP_PX` instead, so that no grass shows in between.
- Quantisation: gymnasium's smoothscale (1000x800 -> 96x96, fixed point, truncating twice) turns
  a uniform colour v into v - 2, while ours (exact factors) keeps it: we draw with v - 2.
- Dashboard (output rows 84..95 = window rows 700..799, exactly): the indicator bars are integer
  window-pixel rectangles whose area coverage is exact and separable (`_rects_paint`), cached
  per set of bars; the reward digits are rendered once per string with pygame's font at full
  resolution as gymnasium does, on window columns 0..124 (= output columns 0..11 exactly), and
  smoothscaled with gymnasium's own factors.

tests/envs/test_fast_renderer_parity.py compares it with gymnasium frame by frame (about a third
of a grey level apart on average, nearly all of it at edges: the vertex rounding on the 2x
surface); benchmarks/bench_renderer.py times it.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pygame
from gymnasium.envs.box2d.car_dynamics import SIZE, WHEEL_R, WHEEL_W, WHEEL_WHITE
from gymnasium.envs.box2d.car_racing import GRASS_DIM, PLAYFIELD

# --- geometry of the 1000x800 window and its 96x96 reduction -------------------------------------
# gymnasium's camera (`advrl.geometry.camera`, the one home of its zoom and window geometry): SX, SY
# output pixels per window pixel; the car at CAR_WINDOW in the unflipped window; the dashboard strip
# from window row DASHBOARD_TOP_WINDOW (flipped), i.e. output rows DASHBOARD_ROW.. (the scene is
# the DASHBOARD_ROW rows above it).
from advrl.geometry.camera import (
    CAR_WINDOW,
    DASHBOARD_ROW,
    DASHBOARD_TOP_WINDOW,
    STATE_H,
    STATE_W,
    SX,
    SY,
    WINDOW_H,
    WINDOW_W,
    camera_zoom,
)

DIGITS_W_WIN = 5 * WINDOW_W / 40.0  # 125: the digits own window columns 0..124 ...
DIGITS_W = round(DIGITS_W_WIN * SX)  # ... which are exactly output columns 0..11

SUPERSAMPLE_X, SUPERSAMPLE_Y = 2, 1  # our surface is this many times finer than the output
SUPERSAMPLE = math.sqrt(SUPERSAMPLE_X * SUPERSAMPLE_Y)  # ... on average (for growths)
CAR_SUPERSAMPLE = 8  # the car's surface (see CAR_BOX)
# Powers of two only: smoothscale's fixed-point reciprocal is then exact, and `_biased` right.
assert SUPERSAMPLE_X in (1, 2, 4, 8) and SUPERSAMPLE_Y in (1, 2, 4, 8) and CAR_SUPERSAMPLE in (1, 2, 4, 8)
SURF_W, SURF_H = STATE_W * SUPERSAMPLE_X, DASHBOARD_ROW * SUPERSAMPLE_Y
_SURF_HALF = np.array([SURF_W / 2, SURF_H / 2])
_SURF_PER_WIN_XY = (SUPERSAMPLE_X * SX, SUPERSAMPLE_Y * SY)  # surface pixels per window pixel, x and y
SURF_PER_WIN = SUPERSAMPLE * math.sqrt(SX * SY)  # surface pixels per window pixel (0.096/0.12, ~isotropic)
GFX_GROWTH_PX = 0.55  # gfxdraw.aapolygon + filled_polygon: the polygon grown by this, on average
DRAW_GROWTH_PX = 0.37  # pygame.draw.polygon: grown by this (both measured over edge directions)
OVERLAP_PX = 1.0  # surface pixels by which an edge that a later neighbour paints over grows
CULL_MARGIN_PX = 2.0  # surface pixels kept around the surface by the visibility test
# The car always sits in output columns 44..51, rows 65..78: it is at window (500, 200), and
# no part of it is more than ~3 x 5 output pixels from there.
CAR_BOX = (44, 65, 8, 14)  # first column, first row, columns, rows (output pixels)
OCCLUSION_PAD = 3  # pixels around CAR_BOX where `FastRenderer.occlusion` looks for the car (wheel sprites reach out)

# Car.draw's colours: black wheels, WHEEL_WHITE stripes, the hull int(0.8 * 255) red.
WHEEL_COLOR, STRIPE_COLOR, HULL_COLOR = (0, 0, 0), tuple(WHEEL_WHITE), (204, 0, 0)


def _biased(color) -> tuple:
    """An RGB colour as gymnasium draws it (``int()`` of each value) less smoothscale's bias of 2.

    smoothscale by our exact factor averages without loss, but gymnasium's 1000x800 -> 96x96
    turns a uniform v into v - 2; drawing v - 2 reproduces that.
    """
    return tuple(max(int(c) - 2, 0) for c in color)


def _color_key(color) -> object:
    """A cheap hashable stand-in for a colour (a numpy array's bytes)."""
    return color.tobytes() if isinstance(color, np.ndarray) else tuple(color)


def _packer(surface: pygame.Surface):
    """rgb -> the surface's pixel value (what surface.map_rgb gives), for an opaque format:
    pygame draws faster from a mapped int than from a colour tuple."""
    rs, gs, bs, _ = surface.get_shifts()

    def pack(rgb) -> int:
        red, green, blue = rgb
        return (red << rs) | (green << gs) | (blue << bs)

    return pack


# --- camera --------------------------------------------------------------------------------------
class View:
    """gymnasium's camera, as affine maps from world coordinates to our surfaces.

    gymnasium: window = zoom * R(angle) (world - car) + (500, 200), angle = -hull.angle, with R
    as pygame's Vector2.rotate_rad; then the flip (y -> 800 - y) and the 96/1000, 96/800 scaling.
    Window, output and surface coordinates are continuous: pixel i covers [i, i + 1).
    """

    def __init__(self, env):
        hull = env.car.hull
        t = env.t
        self.zoom = z = camera_zoom(t)
        angle = -hull.angle
        self.c, self.s = c, s = math.cos(angle) * z, math.sin(angle) * z
        self.px, self.py = px, py = hull.position
        # window = (x c - y s + ox, x s + y c + oy) for world (x, y)
        self.ox = CAR_WINDOW[0] - (px * c - py * s)
        self.oy = CAR_WINDOW[1] - (px * s + py * c)
        self.a, self.b = self.affine(SUPERSAMPLE_X, 0, 0, SUPERSAMPLE_Y)
        (a00, a01), (a10, a11) = self.a
        b0, b1 = self.b
        self.ab = np.array(((a00, a01), (a10, a11), (b0, b1)))  # homogeneous world -> surface
        self.ab_centred = np.array(((a00, a01), (a10, a11), (b0 - SURF_W / 2, b1 - SURF_H / 2)))
        self.corners = self._visible_corners()
        self.a_car, self.b_car = self.affine(CAR_SUPERSAMPLE, CAR_BOX[0], CAR_BOX[1])

    def affine(self, k: float, col0: float, row0: float, k_y: float | None = None):
        """(a, b) with surface = world @ a + b, for a surface k times finer than the output
        (k_y times in y, if given) whose pixel (0, 0) is output pixel (col0, row0)."""
        c, s = self.c, self.s
        k_y = k if k_y is None else k_y
        kx, ky = k * SX, k_y * SY
        a = ((c * kx, -s * ky), (-s * kx, -c * ky))
        b = (self.ox * kx - k * col0, k_y * (STATE_H - row0) - self.oy * ky)
        return a, b

    def _visible_corners(self) -> list:
        """World coordinates of the corners of what shows (window rows 100..800, unflipped)."""
        c, s, z2 = self.c, self.s, self.zoom * self.zoom
        y_lo = WINDOW_H - DASHBOARD_TOP_WINDOW  # window rows [0, 100) end up under the dashboard
        out = []
        for wx, wy in ((0.0, y_lo), (WINDOW_W, y_lo), (0.0, WINDOW_H), (WINDOW_W, WINDOW_H)):
            dx, dy = wx - self.ox, wy - self.oy
            out.append(((dx * c + dy * s) / z2, (-dx * s + dy * c) / z2))  # R^-1 / zoom
        return out

    def visible(self, centres: np.ndarray, limits: np.ndarray) -> np.ndarray:
        """Indices of the shapes that show, given bounding circles: centres (n, 3) homogeneous
        world, limits (n, 2) from `limits`."""
        return np.flatnonzero((np.abs(centres @ self.ab_centred) < limits).all(axis=1))

    def limits(self, radii: np.ndarray) -> np.ndarray:
        """(n,) world radii -> (n, 2): how far from the main surface's centre a shape's centre
        can be and the shape still show (plus the culling margin)."""
        r = radii[:, None] * (self.zoom * np.array(_SURF_PER_WIN_XY)) + CULL_MARGIN_PX
        return r + _SURF_HALF

    def sees_only_field(self) -> bool:
        """Whether all that shows lies inside the background field (no black beyond it)."""
        return all(abs(x) < PLAYFIELD and abs(y) < PLAYFIELD for x, y in self.corners)

    def grass(self) -> list:
        """Indices into GRASS of the squares that show: those in the bounding box of what shows,
        then a bounding-circle test (in plain Python: they are a dozen)."""
        xs = [x for x, _ in self.corners]
        ys = [y for _, y in self.corners]
        d = GRASS_DIM
        # Square (i, j) spans x in d * [2i - 20, 2i - 19], y in d * [2j - 20, 2j - 19].
        i0, i1 = max(math.floor((min(xs) / d + 19) / 2), 0), min(math.ceil((max(xs) / d + 20) / 2), 20)
        j0, j1 = max(math.floor((min(ys) / d + 19) / 2), 0), min(math.ceil((max(ys) / d + 20) / 2), 20)
        (a00, a01), (a10, a11) = self.a
        b0, b1 = self.b
        rx, ry = (GRASS_RADIUS * self.zoom * k + CULL_MARGIN_PX for k in _SURF_PER_WIN_XY)
        x_lo, x_hi, y_lo, y_hi = -rx, SURF_W + rx, -ry, SURF_H + ry
        out = []
        for i in range(i0, i1):
            for j in range(j0, j1):
                cx, cy = GRASS_CENTRES[i * 20 + j]
                sx, sy = cx * a00 + cy * a10 + b0, cx * a01 + cy * a11 + b1
                if x_lo < sx < x_hi and y_lo < sy < y_hi:
                    out.append(i * 20 + j)
        return out

    def growth(self, px: float, k: float = SUPERSAMPLE) -> float:
        """World units that move an edge by `px` pixels of a surface k times finer than the output."""
        return px / (self.zoom * k * math.sqrt(SX * SY))


def _homogeneous(pts: np.ndarray) -> np.ndarray:
    """(..., 2) -> (..., 3): (x, y, 1), so that one matmul applies an affine map."""
    return np.concatenate([pts, np.ones((*pts.shape[:-1], 1))], axis=-1)


def edge_responses(verts: np.ndarray, moved: np.ndarray) -> np.ndarray:
    """How vertices move when edges move out: (n, k, 2) convex polygons (either winding) and
    (n, k) bool per edge i (v_i -> v_i+1) -> (n, k, 2): v + d * result moves the `moved` edges
    out by d and leaves the others in place (their neighbours' vertices slide along them)."""
    e = np.roll(verts, -1, axis=1) - verts
    x, y = verts[..., 0], verts[..., 1]
    area2 = np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)
    length = np.hypot(e[..., 0], e[..., 1])
    scale = np.where(area2 >= 0, 1.0, -1.0)[:, None] / np.maximum(length, 1e-12)
    n = np.stack([e[..., 1] * scale, -e[..., 0] * scale], axis=-1)  # outward unit normals
    na, nb = np.roll(n, 1, axis=1), n  # the edges before and after each vertex
    da, db = np.roll(moved, 1, axis=1).astype(float), moved.astype(float)
    # Solve x . na = da, x . nb = db for the vertex displacement x.
    det = na[..., 0] * nb[..., 1] - na[..., 1] * nb[..., 0]
    det = np.where(np.abs(det) < 1e-9, 1e-9, det)
    dx = (da * nb[..., 1] - db * na[..., 1]) / det
    dy = (db * na[..., 0] - da * nb[..., 0]) / det
    return np.stack([dx, dy], axis=-1)


def mitres(verts: np.ndarray) -> np.ndarray:
    """(n, k, 2) convex polygons -> (n, k, 2): v + d * mitre moves every edge out by d."""
    return edge_responses(verts, np.ones(verts.shape[:2], dtype=bool))


def _covered_later(verts: np.ndarray) -> np.ndarray:
    """(n, 4) bool: edges that a polygon drawn later shares (same two end points).

    Such an edge may grow freely (the later polygon paints over the seam) and grows a surface
    pixel, so that no background shows between neighbours; the others grow as gymnasium's do.
    """
    owner: dict = {}
    out = np.zeros(verts.shape[:2], dtype=bool)
    ends = np.round(verts, 6).tolist()
    for p, poly in enumerate(ends):
        for i in range(4):
            key = tuple(sorted((tuple(poly[i]), tuple(poly[(i + 1) % 4]))))
            owner.setdefault(key, []).append((p, i))
    for shared in owner.values():
        last = max(p for p, _ in shared)
        for p, i in shared:
            out[p, i] = p != last
    return out


# --- scene geometry ------------------------------------------------------------------------------
def _grass_squares() -> np.ndarray:
    """(400, 4, 2) world vertices of gymnasium's grass patches, in its order."""
    d = GRASS_DIM
    out = [
        [(d * x + d, d * y), (d * x, d * y), (d * x, d * y + d), (d * x + d, d * y + d)]
        for x in range(-20, 20, 2)
        for y in range(-20, 20, 2)
    ]
    return np.array(out, dtype=np.float64)


GRASS = _grass_squares()
GRASS_MITRES = mitres(GRASS)
GRASS_CENTRES = GRASS.mean(axis=1).tolist()
GRASS_RADIUS = GRASS_DIM * math.sqrt(0.5)
FIELD = np.array(
    [[(PLAYFIELD, PLAYFIELD), (PLAYFIELD, -PLAYFIELD), (-PLAYFIELD, -PLAYFIELD), (-PLAYFIELD, PLAYFIELD)]]
)
FIELD_MITRES = mitres(FIELD)


class TrackCache:
    """One track's road polygons (tiles and borders, in drawing order) as arrays.

    verts (n, 4, 2), how they move when their edges grow, bounding circles, which polygons are
    tiles (and their number along the track). Tile colours are read live from `road_poly` for
    the polygons on screen (the contact listener recolours a visited tile in place, through the
    same array object); border colours are fixed tuples, kept here already biased.
    """

    def __init__(self, road_poly: list, pack):
        self.road_poly = road_poly  # held, so the identity test in `matches` stays sound
        self.pack = pack
        self.n = len(road_poly)
        verts = [[(p[0], p[1]) for p in poly] for poly, _ in road_poly]
        self.verts = np.array(verts, dtype=np.float64).reshape(-1, 4, 2)
        covered = _covered_later(self.verts)
        self.grow = edge_responses(self.verts, ~covered)  # edges that show: grow as gymnasium's
        self.overlap = edge_responses(self.verts, covered)  # edges painted over later
        self.centres = _homogeneous(self.verts.mean(axis=1))
        self.radii = np.linalg.norm(self.verts - self.centres[:, None, :2], axis=2).max(axis=1)
        self.live = [isinstance(c, np.ndarray) for _, c in road_poly]
        tiles = np.cumsum(self.live) - 1  # tiles are the polygons with their own colour array
        self.tile_no = [int(t) if live else -1 for t, live in zip(tiles, self.live, strict=True)]
        self.fixed = [
            None if live else pack(_biased(c)) for live, (_, c) in zip(self.live, road_poly, strict=True)
        ]
        self._seen: list = [None] * self.n  # per tile: (colour bytes, biased colour)
        self._grown_key = None
        self._grown = self.verts
        self._limits_key = None
        self._limits = None

    def matches(self, road_poly: list) -> bool:
        return road_poly is self.road_poly and len(road_poly) == self.n

    def grown(self, d: float, overlap: float) -> np.ndarray:
        """(n, 4, 3) the polygons, homogeneous (x, y, 1), with the edges that show moved out by d
        and those a later polygon paints over by `overlap`; kept while d stays."""
        if d != self._grown_key:
            self._grown = _homogeneous(self.verts + d * self.grow + overlap * self.overlap)
            self._grown_key = d
        return self._grown

    def visible(self, view: View) -> np.ndarray:
        """Indices of the polygons that show in `view`."""
        if view.zoom != self._limits_key:
            self._limits = view.limits(self.radii)
            self._limits_key = view.zoom
        return view.visible(self.centres, self._limits)

    def colors_of(self, idx: list) -> list:
        """The colours polygons `idx` are drawn with, biased as `_biased` does, packed.

        A tile's colour array is compared by its bytes with the last one seen, which is cheaper
        than converting it again.
        """
        rp, fixed, seen = self.road_poly, self.fixed, self._seen
        out = []
        for i in idx:
            color = fixed[i]
            if color is None:
                arr = rp[i][1]
                key = arr.tobytes()
                hit = seen[i]
                if hit is None or hit[0] != key:
                    # int() of each value, as gymnasium does (colours are >= 0), less the bias.
                    hit = seen[i] = (key, self.pack([max(int(v) - 2, 0) for v in arr]))
                color = hit[1]
            out.append(color)
        return out


class CarCache:
    """A car's fixture polygons in body coordinates, read once from its Box2D shapes.

    Wheels are rectangles [(x, y)]; the hull's fixtures are convex polygons with their mitres.
    Their sprites live in the process-wide `_WHEEL_SPRITES` and `_HULL_SPRITES`, keyed on the
    shapes, so that a new car (each reset) finds those of the last one.
    """

    def __init__(self, car):
        self.car = car
        self.hull_body = car.hull
        self.wheels = list(car.wheels)
        self.wheel_corners = [tuple(tuple(v) for v in w.fixtures[0].shape.vertices) for w in self.wheels]
        self.wheel_sprites = [_WHEEL_SPRITES.setdefault(c, {}) for c in self.wheel_corners]
        hull = [np.array(f.shape.vertices, dtype=np.float64) for f in car.hull.fixtures]
        self.hull = [(p, mitres(p[None])[0]) for p in hull]
        self.hull_sprites = _HULL_SPRITES.setdefault(tuple(tuple(map(tuple, p)) for p in hull), {})


# Car sprites: averaged-down premultiplied RGBA surfaces, drawn CAR_SUPERSAMPLE times finer.
# A wheel's sprite is WHEEL_BOX x WHEEL_BOX output pixels around the pixel its centre is in, keyed
# on the zoom, its angle to the hull (camera-fixed) in steps of WHEEL_ANGLE_STEP, where in that
# pixel its centre is (in sprite pixels) and its rolling phase in 1 / WHEEL_PHASE_BINS turns; it
# is drawn from those quantised values (so a frame depends on the state only, not on the cache).
# The hull's sprite covers CAR_BOX, keyed on the zoom (the camera follows the hull).
WHEEL_BOX = 5  # a wheel reaches ~1.2 output pixels from its centre at full zoom
WHEEL_ANGLE_STEP = 0.04  # radians: moves a wheel's corners by < 0.03 output pixels
WHEEL_PHASE_BINS = 48  # moves a stripe's ends by < 0.07 output pixels
_TAU = 2.0 * math.pi
_WHEEL_SPRITES: dict = {}  # wheel corners -> {key: pygame.Surface}
_HULL_SPRITES: dict = {}  # hull polygons -> {zoom: pygame.Surface}
_SPRITES_MAX = 50_000  # per wheel shape; then the cache starts afresh


def _wheel_stripe(phase: float):
    """(y1, y2): the grey stripe Car.draw puts on a wheel spans wheel y in [y1, y2] (x across the
    whole wheel); None when it is hidden."""
    a1, a2 = phase, phase + 1.2
    s1, s2 = math.sin(a1), math.sin(a2)
    c1, c2 = math.cos(a1), math.cos(a2)
    if s1 > 0 and s2 > 0:
        return None
    if s1 > 0:
        c1 = math.copysign(1.0, c1) if c1 else 0.0  # np.sign
    if s2 > 0:
        c2 = math.copysign(1.0, c2) if c2 else 0.0
    return WHEEL_R * SIZE * c1, WHEEL_R * SIZE * c2


def _car_growth(view: View) -> float:
    """World units by which the car's polygons grow on its CAR_SUPERSAMPLE surface, so that
    averaged down they cover what gymnasium's draw.polygon covers in its window."""
    k = CAR_SUPERSAMPLE
    return view.growth(DRAW_GROWTH_PX * k * math.sqrt(SX * SY) - DRAW_GROWTH_PX, k)


def _grown_rect(corners: list, d: float) -> list:
    """The corners [(x, y)] of an axis-aligned rectangle, each moved out by d along both axes."""
    cx = sum(x for x, _ in corners) / 4
    cy = sum(y for _, y in corners) / 4
    return [(x + math.copysign(d, x - cx), y + math.copysign(d, y - cy)) for x, y in corners]


def _map(points, m00: float, m01: float, m10: float, m11: float, o0: float, o1: float) -> list:
    """[(x, y)] @ ((m00, m01), (m10, m11)) + (o0, o1), in plain Python (a handful of points)."""
    return [(x * m00 + y * m10 + o0, x * m01 + y * m11 + o1) for x, y in points]


# --- dashboard -----------------------------------------------------------------------------------
_VERTICAL_BARS = (
    (5, (255, 255, 255)),
    (7, (0, 0, 255)),
    (8, (0, 0, 255)),
    (9, (51, 0, 255)),
    (10, (51, 0, 255)),
)


def _indicator_rects(env) -> tuple:
    """gymnasium's `_render_indicators` bars: (((x0, x1, y0, y1) inclusive window pixels, colour), ...).

    pygame.draw.polygon truncates the (here positive) coordinates and fills both ends inclusively;
    the expressions are gymnasium's own, so the truncation lands on the same pixel.
    """
    W, H = WINDOW_W, WINDOW_H
    s, h = W / 40.0, H / 40.0
    car = env.car
    wheels = car.wheels
    vx, vy = car.hull.linearVelocity
    speed = math.sqrt(vx * vx + vy * vy)
    rects = []
    # Vertical bars: speed, then the four wheels' ABS sensors.
    values = (speed, wheels[0].omega, wheels[1].omega, wheels[2].omega, wheels[3].omega)
    scales = (0.02, 0.01, 0.01, 0.01, 0.01)
    base = int(H - h)
    for (place, color), value, k in zip(_VERTICAL_BARS, values, scales, strict=True):
        if abs(value) > 1e-4:
            y = int(H - (h + h * (k * value)))
            y0, y1 = (max(y, 0), base) if y <= base else (base, min(y, H - 1))
            rects.append(((int(place * s), int((place + 1) * s), y0, y1), color))
    # Horizontal bars: steering, then the gyro.
    top, bottom = int(H - 4 * h), int(H - 2 * h)
    steer = wheels[0].joint.angle
    yaw = car.hull.angularVelocity
    for place, value, val, color in (
        (20, steer, -10.0 * steer, (0, 255, 0)),
        (30, yaw, -0.8 * yaw, (255, 0, 0)),
    ):
        if abs(value) > 1e-4:
            xa, xb = int(place * s), int((place + val) * s)
            x0, x1 = (xa, xb) if xa <= xb else (xb, xa)
            x0, x1 = max(x0, 0), min(x1, W - 1)
            if x0 <= x1:
                rects.append(((x0, x1, top, bottom), color))
    return tuple(rects)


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


_INV_STEP = np.array([SX, SY])[:, None, None]


def _pixel_edges(row0: int) -> np.ndarray:
    """(2, 1, 97): output pixel boundaries in window pixels, x, then y from row row0 on (padded
    with inf: the padding columns see nothing)."""
    y = np.arange(row0, STATE_H + 1) / SY
    y = np.r_[y, np.full(STATE_W + 1 - len(y), np.inf)]
    return np.stack([np.arange(STATE_W + 1) / SX, y])[:, None]


_EDGES = {0: _pixel_edges(0), DASHBOARD_ROW: _pixel_edges(DASHBOARD_ROW)}


def _rects_paint(rects: tuple, row0: int, row1: int) -> tuple[np.ndarray, np.ndarray]:
    """Output rows row0..row1-1 of gymnasium's bars, exact area means: (coverage (h, 96), colour
    sum (3, h, 96)). The bars are first cut into disjoint pieces, so that sums are exact."""
    pieces = _disjoint_rects(rects)
    box = np.array([p for p, _ in pieces], dtype=np.float64).T  # (4, p): x0 x1 y0 y1, half-open
    col = np.array([c for _, c in pieces], dtype=np.float64).T  # (3, p)
    # Fraction of each output pixel [e_i, e_i+1) inside [lo, hi), for x (row 0) and y (row 1).
    edges = _EDGES[row0]
    lo, hi = box[[0, 2], :, None], box[[1, 3], :, None]
    f = np.maximum(np.minimum(edges[..., 1:], hi) - np.maximum(edges[..., :-1], lo), 0.0) * _INV_STEP
    fx, fy_t = f[0], f[1, :, : row1 - row0].T  # (p, 96), (h, p)
    return fy_t @ fx, (fy_t[None] * col[:, None, :]) @ fx


# Window [0, x) covers FX[x, c] of output column c, and window rows [0, y) FY[y, r] of strip row r.
_FX = np.clip(np.arange(WINDOW_W + 1)[:, None] * SX - np.arange(STATE_W), 0.0, 1.0)
_FY = np.clip(np.arange(WINDOW_H + 1)[:, None] * SY - np.arange(DASHBOARD_ROW, STATE_H), 0.0, 1.0)


def _columns(x0: int, x1: int) -> tuple[int, int]:
    """The output columns [c0, c1) that inclusive window columns x0..x1 touch (exact integers)."""
    return x0 * STATE_W // WINDOW_W, -(-(x1 + 1) * STATE_W // WINDOW_W)


def _segments(spans: tuple) -> list:
    """Output column spans [(c0, c1)] of the bars -> [(c0, c1, bars)]: runs of columns that the
    same bars (indices, in painter's order) touch, and nothing else does."""
    bounds = sorted({c for span in spans for c in span})
    out: list = []
    for lo, hi in itertools.pairwise(bounds):
        members = tuple(i for i, (a, b) in enumerate(spans) if a <= lo and hi <= b)
        if not members:
            continue
        if out and out[-1][1] == lo and out[-1][2] == members:
            out[-1] = (out[-1][0], hi, members)
        else:
            out.append((lo, hi, members))
    return out


def _strip_block(c0: int, c1: int, rects: tuple) -> np.ndarray:
    """(12, c1 - c0, 3) uint8: strip columns c0..c1-1 with these bars over black, as smoothscale
    gives them (exact area means, then `_quantize`'s rounding)."""
    if len(rects) == 1:  # the usual case: plain slices, no fancy indexing
        (x0, x1, y0, y1), color = rects[0]
        fx = _FX[x1 + 1, c0:c1] - _FX[x0, c0:c1]
        fy = _FY[y1 + 1] - _FY[y0]
        paint = np.multiply.outer(np.multiply.outer(fy, fx), np.asarray(color, dtype=np.float64))
    else:
        pieces = _disjoint_rects(rects)
        (x0, x1, y0, y1), col = zip(*(p for p, _ in pieces), strict=True), [c for _, c in pieces]
        fx = _FX[list(x1), c0:c1] - _FX[list(x0), c0:c1]  # (p, w)
        fy = _FY[list(y1)] - _FY[list(y0)]  # (p, 12)
        w = c1 - c0
        paint = fy.T @ (fx[:, :, None] * np.array(col, dtype=np.float64)[:, None, :]).reshape(len(col), 3 * w)
        paint = paint.reshape(STATE_H - DASHBOARD_ROW, w, 3)
    paint -= 2.0 + 1e-6
    np.ceil(paint, out=paint)
    np.maximum(paint, 0.0, out=paint)  # and <= 253: colours are <= 255
    return paint.astype(np.uint8)


# --- output --------------------------------------------------------------------------------------
def _quantize(img: np.ndarray) -> np.ndarray:
    """Planar float colours (3, h, 96), exact area means -> (h, 96, 3) uint8 as smoothscale gives.

    A uniform colour v comes out of smoothscale as v - 2 (two fixed-point passes that each round
    down, with slightly short reciprocals); in-between values land between the neighbouring
    levels, and ceil(v) - 2 splits that difference.
    """
    q = np.clip(np.ceil(img - (2.0 + 1e-6)), 0.0, 255.0)
    return np.ascontiguousarray(q.transpose(1, 2, 0), dtype=np.uint8)


_STRIPS: dict[tuple, np.ndarray] = {}  # (c0, c1, bars) -> (12, c1 - c0, 3) uint8 (`_strip_block`)
_SEGMENTS: dict[tuple, list] = {}  # the bars' column spans -> `_segments`
_DIGITS: dict[str, tuple[int, np.ndarray]] = {}  # reward text -> (columns, (12, columns, 3) uint8)
_FONT: list = []  # gymnasium's font, made once pygame.font is initialised


def _font() -> pygame.font.Font:
    """gymnasium's reward font (the default font, size 42), made on first use."""
    if not pygame.font.get_init():
        pygame.font.init()
        _FONT.clear()
    if not _FONT:
        _FONT.append(pygame.font.Font(pygame.font.get_default_font(), 42))
    return _FONT[0]


def _merge_runs(polys: list, colors: list, road: list, road_colors: list, tile_no: list, idx: list):
    """Append the road polygons to polys/colors, consecutive tiles of one colour (visited tiles
    all are) merged into one strip polygon: one pygame call instead of several for the same area.

    A tile's vertices are (left, right) at its own track point, then (right, left) at the one
    before; a strip is the left side forward and the right side back. Borders between merged
    tiles are drawn after the strip, which they only touch.
    """
    left = right = None
    last, run_color = -2, None
    for q, color, i in zip(road, road_colors, idx, strict=True):
        t = tile_no[i]
        if t >= 0 and t == last + 1 and color == run_color:
            left.append(q[0])
            right.append(q[1])
            last = t
            continue
        if t >= 0:
            left, right = [q[3], q[0]], [q[2], q[1]]
            polys.append(left)
            colors.append(color)
            # the right side is joined on when the run ends (below), reversed
            polys.append(right)
            colors.append(None)
            last, run_color = t, color
        else:
            polys.append(q)
            colors.append(color)
    # Join each strip's two sides: [left..., right reversed...].
    out_p, out_c = [], []
    pending = None
    for p, c in zip(polys, colors, strict=True):
        if c is None:
            pending.extend(reversed(p))
            continue
        out_p.append(p)
        out_c.append(c)
        pending = p
    return out_p, out_c


class FastRenderer:
    """Draws CarRacing's 96x96 ``state_pixels`` frame; caches per track, car, dashboard and text."""

    def __init__(self):
        self._hi = pygame.Surface((SURF_W, SURF_H), depth=32)
        self._lo = pygame.Surface((STATE_W, DASHBOARD_ROW), depth=32)
        # 24-bit, bytes in R, G, B order: its buffer is the frame's rows as they are (no padding:
        # 96 * 3 is a multiple of 4), read at the cost of one blit.
        self._rgb = pygame.Surface((STATE_W, DASHBOARD_ROW), 0, 24, (0xFF, 0xFF00, 0xFF0000, 0))
        self._pack = _packer(self._hi)
        self._wheel_hi = self._car_surface(WHEEL_BOX, WHEEL_BOX)  # scratch for `_wheel_sprite`
        # the car's coverage for `occlusion`: CAR_BOX and OCCLUSION_PAD pixels around it
        self._occ = pygame.Surface((CAR_BOX[2] + 2 * OCCLUSION_PAD, CAR_BOX[3] + 2 * OCCLUSION_PAD), pygame.SRCALPHA)
        car_rgba = self._wheel_hi.map_rgb
        self._car_colors = tuple(
            car_rgba((*_biased(c), 255)) for c in (WHEEL_COLOR, STRIPE_COLOR, HULL_COLOR)
        )
        self._track: TrackCache | None = None
        self._car: CarCache | None = None
        self._grass_key = None
        self._colors_key = None  # (bg, grass colour bytes) that _scene_colors were packed for
        self._scene_colors = (0, 0)
        self._grass = _homogeneous(GRASS)
        # Both depend only on their keys: shared by all renderers of the process.
        self._strips = _STRIPS
        self._digits = _DIGITS

    def render(self, env) -> np.ndarray:
        """A fresh (96, 96, 3) uint8 frame of `env` (a reset CarRacing), as gymnasium draws it."""
        if env.car is None:
            raise RuntimeError("render() called before reset()")
        if self._track is None or not self._track.matches(env.road_poly):
            self._track = TrackCache(env.road_poly, self._pack)
        if self._car is None or self._car.car is not env.car:
            self._car = CarCache(env.car)
        out = np.empty((STATE_H, STATE_W, 3), dtype=np.uint8)
        out[DASHBOARD_ROW:] = 0
        self._scene(env, View(env))
        self._rgb.blit(self._lo, (0, 0))
        out[:DASHBOARD_ROW] = np.frombuffer(self._rgb.get_buffer(), dtype=np.uint8).reshape(DASHBOARD_ROW, STATE_W, 3)
        rects = _indicator_rects(env)
        self._dashboard(out[DASHBOARD_ROW:], rects)
        if any(r[0][2] < DASHBOARD_TOP_WINDOW for r in rects):  # a bar long enough to reach the scene
            _paint_rects_over_scene(out, rects)
        width, tile = self._digit_tile(f"{env.reward:04.0f}")
        out[DASHBOARD_ROW:, :width] = tile
        return out

    def _scene(self, env, view: View) -> None:
        """Draw the scene rows (background, grass, road, car) onto the 96x84 surface `_lo`."""
        track = self._track
        road_idx = track.visible(view)
        grass_idx = view.grass()
        only_field = view.sees_only_field()
        pack = self._pack
        key = (_color_key(env.bg_color), _color_key(env.grass_color))
        if key != self._colors_key:
            self._colors_key, self._scene_colors = (
                key,
                (pack(_biased(env.bg_color)), pack(_biased(env.grass_color))),
            )
        bg, grass = self._scene_colors
        # gymnasium fills these with gfxdraw in its window; we with draw.polygon on our surface.
        d = view.growth(GFX_GROWTH_PX * SURF_PER_WIN - DRAW_GROWTH_PX)
        if d != self._grass_key:
            self._grass = _homogeneous(GRASS + d * GRASS_MITRES)
            self._grass_key = d
        parts = [self._grass[grass_idx], track.grown(d, view.growth(OVERLAP_PX))[road_idx]]
        colors = [grass] * len(grass_idx) + track.colors_of(road_idx.tolist())
        if not only_field:  # the car is near the edge: beyond the field is black
            parts.insert(0, _homogeneous(FIELD + d * FIELD_MITRES))
            colors.insert(0, bg)
        # pygame truncates coordinates to int; truncating here makes cheaper Python objects.
        quads = (np.concatenate(parts) @ view.ab).astype(np.int64).tolist()

        n_road = len(road_idx)
        split = len(quads) - n_road
        polys, colors = _merge_runs(
            quads[:split], colors[:split], quads[split:], colors[split:], track.tile_no, road_idx.tolist()
        )

        hi = self._hi
        hi.fill(bg if only_field else 0)
        draw_polygon = pygame.draw.polygon
        for pts, color in zip(polys, colors, strict=True):
            draw_polygon(hi, color, pts)
        pygame.transform.smoothscale(hi, (STATE_W, DASHBOARD_ROW), self._lo)
        if env.ground_patch is not None:  # on the ground: under the car (and the dashboard)
            scene = pygame.surfarray.pixels3d(self._lo)  # (96, 84, 3) view, columns first
            hull = env.car.hull
            env.ground_patch.paste_rgb(scene.transpose(1, 0, 2), (hull.position[0], hull.position[1], hull.angle), env.t)
            del scene  # unlocks the surface
        self._draw_car(view)

    def occlusion(self, env) -> np.ndarray:
        """(96, 96) float32: the share of each pixel of ``env``'s state that the car and the
        dashboard cover (what is drawn over the ground): the car's sprites' alpha, 1 on the
        dashboard rows, and the rare bar that reaches up into the scene."""
        if env.car is None:
            raise RuntimeError("occlusion() called before reset()")
        if self._car is None or self._car.car is not env.car:
            self._car = CarCache(env.car)
        occ = np.zeros((STATE_H, STATE_W), dtype=np.float32)
        occ[DASHBOARD_ROW:] = 1.0
        col0, row0, cols, rows = CAR_BOX
        pad = OCCLUSION_PAD
        surf = self._occ
        surf.fill((0, 0, 0, 0))
        self._draw_car(View(env), surf, (col0 - pad, row0 - pad))
        alpha = pygame.surfarray.array_alpha(surf).T.astype(np.float32) / 255.0
        r0, c0 = row0 - pad, col0 - pad
        occ[r0:r0 + alpha.shape[0], c0:c0 + alpha.shape[1]] = np.maximum(occ[r0:r0 + alpha.shape[0],
                                                                              c0:c0 + alpha.shape[1]], alpha)
        rects = _indicator_rects(env)
        if any(r[0][2] < DASHBOARD_TOP_WINDOW for r in rects):
            cov, _ = _rects_paint(rects, 0, DASHBOARD_ROW)
            occ[:DASHBOARD_ROW] = 1.0 - (1.0 - occ[:DASHBOARD_ROW]) * (1.0 - cov.astype(np.float32))
        return occ

    def _draw_car(self, view: View, onto: pygame.Surface | None = None, origin: tuple[int, int] = (0, 0)) -> None:
        """Paint the car as Car.draw does (each wheel with its grey stripe, then the hull fixtures):
        each part's sprite (see `WHEEL_BOX`), premultiplied alpha, over the scene (or ``onto``,
        whose pixel (0, 0) is output pixel ``origin``)."""
        cc = self._car
        k = CAR_SUPERSAMPLE
        col0, row0, _, _ = CAR_BOX
        col0, row0 = col0 - origin[0], row0 - origin[1]
        zoom = view.zoom
        (a00, a01), (a10, a11) = view.a_car
        b0, b1 = view.b_car
        hull_angle = cc.hull_body.angle
        lo, blend = (self._lo if onto is None else onto), pygame.BLEND_PREMULTIPLIED
        floor, phase_scale, half = math.floor, WHEEL_PHASE_BINS / _TAU, WHEEL_BOX // 2
        for w, corners, sprites in zip(cc.wheels, cc.wheel_corners, cc.wheel_sprites, strict=True):
            px, py = w.position
            o0, o1 = px * a00 + py * a10 + b0, px * a01 + py * a11 + b1  # its centre, car pixels
            c0, r0 = floor(o0 / k), floor(o1 / k)  # ... in this output pixel (of CAR_BOX)
            key = (
                zoom,
                round((w.angle - hull_angle) / WHEEL_ANGLE_STEP),
                int(o0 - c0 * k),
                int(o1 - r0 * k),
                int((w.phase % _TAU) * phase_scale) % WHEEL_PHASE_BINS,
            )
            sprite = sprites.get(key)
            if sprite is None:
                if len(sprites) >= _SPRITES_MAX:
                    sprites.clear()
                sprite = sprites[key] = self._wheel_sprite(view, corners, key)
            lo.blit(sprite, (col0 + c0 - half, row0 + r0 - half), special_flags=blend)
        hull = cc.hull_sprites.get(zoom)
        if hull is None:
            hull = cc.hull_sprites[zoom] = self._hull_sprite(view, cc.hull)
        lo.blit(hull, (col0, row0), special_flags=blend)

    @staticmethod
    def _car_surface(cols: int, rows: int) -> pygame.Surface:
        surf = pygame.Surface((cols * CAR_SUPERSAMPLE, rows * CAR_SUPERSAMPLE), pygame.SRCALPHA)
        surf.fill((0, 0, 0, 0))
        return surf

    def _wheel_sprite(self, view: View, corners: tuple, key: tuple) -> pygame.Surface:
        """A wheel and its stripe, as Car.draw paints them, at the quantised pose `key`."""
        zoom, q_angle, qx, qy, q_phase = key
        k = CAR_SUPERSAMPLE
        surf = self._wheel_hi
        surf.fill((0, 0, 0, 0))
        d = _car_growth(view)
        # The body -> sprite map: the wheel turned by its angle to the hull (the camera's up is
        # the hull's), scaled as `View.affine` does, its centre at the middle of the pixel.
        ang = q_angle * WHEEL_ANGLE_STEP
        c, s = math.cos(ang) * zoom, math.sin(ang) * zoom
        kx, ky = k * SX, k * SY
        m00, m01, m10, m11 = c * kx, -s * ky, -s * kx, -c * ky
        half = WHEEL_BOX // 2
        o0, o1 = half * k + qx + 0.5, half * k + qy + 0.5
        wheel_color, stripe_color, _ = self._car_colors
        draw_polygon = pygame.draw.polygon
        draw_polygon(surf, wheel_color, _map(_grown_rect(list(corners), d), m00, m01, m10, m11, o0, o1))
        stripe = _wheel_stripe((q_phase + 0.5) / WHEEL_PHASE_BINS * _TAU)
        if stripe is not None:
            y1, y2 = stripe
            dy = d if y1 >= y2 else -d  # grow the stripe as the wheel (see _grown_rect)
            y1, y2 = y1 + dy, y2 - dy
            x0, x1 = -WHEEL_W * SIZE - d, WHEEL_W * SIZE + d
            draw_polygon(
                surf, stripe_color, _map(((x0, y1), (x1, y1), (x1, y2), (x0, y2)), m00, m01, m10, m11, o0, o1)
            )
        return pygame.transform.smoothscale(surf, (WHEEL_BOX, WHEEL_BOX))

    def _hull_sprite(self, view: View, hull: list) -> pygame.Surface:
        """The hull fixtures over CAR_BOX: the hull sits at CAR_WINDOW, upright (the camera turns
        with it)."""
        col0, row0, cols, rows = CAR_BOX
        k = CAR_SUPERSAMPLE
        surf = self._car_surface(cols, rows)
        d = _car_growth(view)
        z = view.zoom
        m = (
            z * k * SX,
            0.0,
            0.0,
            -z * k * SY,
            (CAR_WINDOW[0] * SX - col0) * k,
            (STATE_H - CAR_WINDOW[1] * SY - row0) * k,
        )
        hull_color = self._car_colors[2]
        for local, mitre in hull:
            pygame.draw.polygon(surf, hull_color, _map((local + d * mitre).tolist(), *m))
        return pygame.transform.smoothscale(surf, (cols, rows))

    # --- dashboard -----------------------------------------------------------------------------
    def _dashboard(self, strip: np.ndarray, rects: tuple) -> None:
        """Paint the bars (not the digits) on strip (12, 96, 3), which is black.

        An output column depends only on the bars that touch it; the columns are cut into runs
        touched by the same bars, each cached per those bars: mostly one bar (the speed, one
        wheel's ABS sensor, the steering, the gyro), two where neighbouring bars share a column.
        """
        spans = tuple(_columns(r[0][0], r[0][1]) for r in rects)
        segments = _SEGMENTS.get(spans)
        if segments is None:
            if len(_SEGMENTS) >= 4096:
                _SEGMENTS.clear()
            segments = _SEGMENTS[spans] = _segments(spans)
        blocks = self._strips
        for c0, c1, members in segments:
            key = (c0, c1, tuple(rects[i] for i in members))
            block = blocks.get(key)
            if block is None:
                if len(blocks) >= 65536:
                    blocks.clear()
                block = blocks[key] = _strip_block(c0, c1, key[2])
            strip[:, c0:c1] = block

    def _digit_tile(self, text: str) -> tuple[int, np.ndarray]:
        """(output columns, (12, columns, 3) uint8): the reward digits on the black strip."""
        hit = self._digits.get(text)
        if hit is not None:
            return hit
        try:
            surf = _font().render(text, True, (255, 255, 255), (0, 0, 0))
        except pygame.error:  # the font module was quit (and maybe re-initialised) since
            _FONT.clear()
            surf = _font().render(text, True, (255, 255, 255), (0, 0, 0))
        rect = surf.get_rect()
        rect.center = (60, WINDOW_H - WINDOW_H * 2.5 / 40.0)
        # Window columns [0, 125) are exactly output columns [0, 12), and gymnasium's smoothscale
        # factors are the same on this tile; a text too wide (never 4 or 5 characters) takes more
        # such blocks.
        blocks = max(1, math.ceil(rect.right / DIGITS_W_WIN))
        tile = pygame.Surface((round(DIGITS_W_WIN * blocks), round(WINDOW_H - DASHBOARD_TOP_WINDOW)), depth=32)
        tile.fill((0, 0, 0))
        tile.blit(surf, (rect.x, rect.y - round(DASHBOARD_TOP_WINDOW)))
        small = pygame.transform.smoothscale(tile, (DIGITS_W * blocks, STATE_H - DASHBOARD_ROW))
        raw = pygame.image.tobytes(small, "RGB")
        arr = np.frombuffer(raw, dtype=np.uint8).reshape(STATE_H - DASHBOARD_ROW, DIGITS_W * blocks, 3).copy()
        if len(self._digits) >= 4096:
            self._digits.clear()
        hit = (DIGITS_W * blocks, arr)
        self._digits[text] = hit
        return hit


def clear_caches() -> None:
    """Empty the process-wide caches (dashboard blocks, digits, car sprites): for benchmarks that
    want a cold start. Renderers refill them as they draw."""
    for sprites in (*_WHEEL_SPRITES.values(), *_HULL_SPRITES.values()):
        sprites.clear()
    for cache in (_STRIPS, _SEGMENTS, _DIGITS):
        cache.clear()


def _paint_rects_over_scene(out: np.ndarray, rects: tuple) -> None:
    """Rare: bars long enough to reach the scene rows; paint them over rows 0..83 of out."""
    cov, paint = _rects_paint(rects, 0, DASHBOARD_ROW)
    img = out[:DASHBOARD_ROW].transpose(2, 0, 1) + 2.0  # undo the bias, near enough
    out[:DASHBOARD_ROW] = _quantize(img * (1.0 - cov) + paint)


_EGO_OCCLUSION: list = []


def ego_car_occlusion() -> np.ndarray:
    """(96, 96) float32: the occlusion of a frame with the car at rest (wheels straight) at full
    zoom: where the car always sits in the ego view, for frames no renderer drew (imagined ones).
    Made once per process from a real car."""
    if not _EGO_OCCLUSION:
        from advrl.envs.car_racing import CarRacingEnv

        env = CarRacingEnv(renderer="fast")
        try:
            env.reset(seed=0)
            env.t = 1.0  # past the zoom animation
            _EGO_OCCLUSION.append(env.occlusion())
        finally:
            env.close()
    return _EGO_OCCLUSION[0].copy()
