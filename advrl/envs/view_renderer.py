"""A differentiable renderer of the agent's 96 x 96 view: the ground from a `GroundMap`, the car
and the dashboard from the car's state, in torch, batched.

`ViewRenderer(ground).frames(states, patch, phi)` draws, for each `CarState` row, the normalised
gray frame gymnasium's ``state_pixels`` gives the agent (``luma / 128 - 1``), differentiable in
the patch and in the state (pose, velocity, yaw rate, steering):

- the scene (rows 0..83): the map's texture, box-filtered once over a pixel's footprint on the
  ground (``prefilter``; a learned map's texels are already pixels' means), sampled through psi at each pixel's centre (or at ``supersample x
  supersample`` points of it, on a texture filtered that much less, averaged:
  `advrl.geometry.view.sample_ground`), as gymnasium's smoothscale averages its window; the
  gradient reaches the pose through the sampling grid. The patch is painted into the texture at
  Phi (`GroundMap.patch_window`, as `GroundMap.with_patch` does), so the car and the dashboard
  lie over it; what it changes in the filtered texture is filtered and sampled on its own, a
  window of the map (sampling is linear in the texture), so a patch costs little more than none.
- the car, over the scene: its place is fixed in the ego view (the camera turns with the hull);
  its coverage and colour are precomputed (`car_layers`: gymnasium's polygons, grown as its
  ``draw.polygon`` grows them, sampled 16 x 16 per pixel) at steering angles ``CAR_STEERS`` and
  interpolated linearly in the steering angle (the front wheels turn with it). The wheels'
  rolling stripe (its phase is not in the state) is its mean over the phase.
- the dashboard (rows 84..95): the black strip and gymnasium's bars at its places and colours
  (`advrl.envs.fast_renderer._indicator_rects` has gymnasium's expressions): the speed (from vx,
  vy), the four ABS sensors, the steering (``-10 * steer``) and the gyro (``-0.8 * yaw_rate``),
  as area coverage of their window-pixel rectangles (`advrl.geometry.view.soft_bars`; pygame's
  truncation of the bars' ends is taken at its mean, half a window pixel), with optionally
  smoothed ends. A wheel's angular speed is not in the state: each wheel is modelled as rolling
  (``omega`` = its ground speed along its own heading / ``WHEEL_R * SIZE``), so the ABS bars
  differ from gymnasium's while a wheel locks under hard braking or spins under full gas. Bars
  long enough to reach above the strip (speeds over 200) are cut at its top; a bar whose value
  is not above gymnasium's threshold of 1e-4 is not drawn (as gymnasium's: no gradient there).
- the reward digits (columns 0..11 of the strip): not a function of the state; a fixed block
  given to the renderer (`digits_block` of a reward, by default 0) or per call.

For many frames with one patch (an unroll's T decisions, drawn one at a time), `patch_change`
makes the patch's change of the map once (a `PatchChange`) and `draw` draws checked states with
it, sampling the change only over the scene pixels it reaches in their views (`change_box`); rows
that each show a patch of their own (attack.eot's conditions in one batch) take one change each,
sampled in one batch (`patch_changes`, a `PatchChanges`). Every state-independent tensor (the
sampling offsets, the car's layers over its box, the dashboard's affine map of the state and its
fixed coverage) is made once per renderer, so a frame costs few torch ops
(tests/envs/test_view_renderer.py::test_a_frame_is_a_small_graph).

States in the zoom animation (``t < 1`` s) are refused, and so are states whose view reads ground
the map does not cover, and a patch whose change mixes in ground around Phi the map does not
cover (`check_patch_coverage`) (`advrl.envs.ground_map.MapCoverageError`, naming the uncovered area).
tests/envs/test_view_renderer_parity.py measures it against gymnasium's own renderer.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium.envs.box2d.car_dynamics import (
    HULL_POLY1,
    HULL_POLY2,
    HULL_POLY3,
    HULL_POLY4,
    SIZE,
    WHEEL_R,
    WHEEL_W,
    WHEEL_WHITE,
    WHEELPOS,
)

from advrl.envs.ground_map import FULL_ZOOM_MIN_T, PIXEL_FOOTPRINT, GroundMap, MapCoverageError, _fmt_box
from advrl.geometry.camera import (
    CAR_WINDOW,
    DASHBOARD_ROW,
    DASHBOARD_TOP_WINDOW,
    FULL_ZOOM,
    STATE_H,
    STATE_W,
    SX,
    SY,
    WINDOW_H,
    WINDOW_W,
)
from advrl.geometry.gray import GRAY_SCALE, GRAY_WEIGHTS
from advrl.geometry.view import (
    GroundSampler,
    box_blur,
    cells_coverage,
    interval_coverage,
    pixel_to_world_matrix,
)

__all__ = ["ViewRenderer", "ViewStateError", "PatchChange", "PatchChanges", "car_layers", "digits_block", "CAR_STEERS",
           "WHEEL_RADIUS", "PIXEL_FOOTPRINT"]


class ViewStateError(ValueError):
    """A car state the view renderer does not draw (zoom animation, bad shape)."""


@dataclass(frozen=True)
class PatchChange:
    """What a patch changes in a renderer's prefiltered map (`ViewRenderer.patch_change`)."""

    texture: torch.Tensor  # (hc, wc) the change, zero on its outer texels inside the map
    world_to_texel: torch.Tensor  # (3, 3) float64: world (x, y, 1) -> the change's texel (col, row, 1)
    box: tuple[int, int, int, int]  # (row0, row1, col0, col1): where it lies in the map's texture


@dataclass(frozen=True)
class PatchChanges:
    """One patch change per batch row (`ViewRenderer.patch_changes`: e.g. each row's patch at its
    own Phi), laid out to be sampled in one batch."""

    textures: torch.Tensor  # (B, H, W) each row's change texture in its top-left corner, zero elsewhere
    z_to_coefficients: torch.Tensor  # (B, 5, 6) float64: each row's `GroundSampler.z_to_coefficients` in that frame
    corners: tuple  # B x (4, 2) float64 world corners of each row's change texture, or None (no change)

    def __len__(self) -> int:
        return len(self.corners)

    def rows(self, index: torch.Tensor) -> PatchChanges:
        """These rows (``(N,)`` long indices), e.g. each repeated for the frames of its start stack."""
        i = index.tolist()
        return PatchChanges(self.textures[index], self.z_to_coefficients[index], tuple(self.corners[j] for j in i))


# The car's box in the ego view (output pixels): fast_renderer's CAR_BOX grown by a pixel, for
# the turned front wheels' corners.
CAR_BOX = (43, 64, 10, 16)  # first column, first row, columns, rows
CAR_SUB = 16  # sample points per pixel side for the car's coverage
CAR_PHASES = 24  # wheel phases the stripe is averaged over
CAR_STEERS = np.linspace(-0.44, 0.44, 23)  # the joint's limits are +-0.4 rad
WHEEL_RADIUS = WHEEL_R * SIZE  # world units: omega = ground speed / WHEEL_RADIUS when rolling
HULL_COLOR, STRIPE_COLOR = (int(0.8 * 255), 0, 0), tuple(WHEEL_WHITE)  # Car.draw's; the wheels are black

# Dashboard bars, gymnasium's `_render_indicators` (window pixels, after the flip).
_S, _H = WINDOW_W / 40.0, WINDOW_H / 40.0
_VERTICAL = ((5, (255, 255, 255)), (7, (0, 0, 255)), (8, (0, 0, 255)), (9, (51, 0, 255)), (10, (51, 0, 255)))
_HORIZONTAL = ((20, (0, 255, 0)), (30, (255, 0, 0)))
_BAR_COLORS = tuple(c for _, c in _VERTICAL) + tuple(c for _, c in _HORIZONTAL)
_VERTICAL_GAINS = (0.02, 0.01, 0.01, 0.01, 0.01)  # of the speed, then the wheels' omega
_HORIZONTAL_GAINS = (-10.0, -0.8)  # of the steering angle, then the yaw rate
_DARKENING = 2.0  # smoothscale's, per colour channel (see fast_renderer._biased)
_BAR_MIN = 1e-4  # gymnasium's `render_if_min`: a bar whose value is not above this is not drawn


def _luma(rgb) -> float:
    return float(np.dot(np.asarray(rgb, dtype=np.float64), GRAY_WEIGHTS.astype(np.float64)))


def _biased_luma(rgb) -> float:
    return _luma([max(int(c) - _DARKENING, 0) for c in rgb])


def _inside_convex(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(N, 2) points, (k, 2) convex polygon (either winding) -> (N,) bool (boundary inside)."""
    e = np.roll(poly, -1, axis=0) - poly
    rel = points[:, None, :] - poly[None]  # (N, k, 2)
    cross = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
    return (cross >= 0).all(1) | (cross <= 0).all(1)


@functools.lru_cache(maxsize=4)
def car_layers(steers: tuple = tuple(CAR_STEERS), sub: int = CAR_SUB, phases: int = CAR_PHASES):
    """The car in the ego view at each steering angle, over `CAR_BOX`.

    Gymnasium's Car.draw at full zoom: the four wheels (black, each with its grey stripe, here the
    mean over ``phases`` rolling phases), then the hull's four polygons (red), every polygon grown
    as pygame's ``draw.polygon`` grows it (`advrl.envs.fast_renderer.DRAW_GROWTH_PX` window
    pixels); the camera turns with the hull, so only the front wheels' angle (the steering)
    changes the picture. Colours are darkened by smoothscale's 2 levels.

    Returns:
        ``(alpha, premultiplied)``: ``(S, rows, cols)`` float64 NumPy arrays: each pixel's covered
        share, and the luma (0..255) of the car's colour times it.
    """
    from advrl.envs.fast_renderer import DRAW_GROWTH_PX, _wheel_stripe, mitres

    col0, row0, cols, rows = CAR_BOX
    d = DRAW_GROWTH_PX / FULL_ZOOM  # world units
    offs = (np.arange(sub) + 0.5) / sub
    u = col0 + (np.arange(cols)[:, None] + offs).ravel()
    v = row0 + (np.arange(rows)[:, None] + offs).ravel()
    uu, vv = np.meshgrid(u, v)  # (rows * sub, cols * sub)
    # state pixel -> the hull's frame (world units): the window before the flip, less the car
    pts = np.stack([(uu.ravel() / SX - CAR_WINDOW[0]) / FULL_ZOOM,
                    (WINDOW_H - vv.ravel() / SY - CAR_WINDOW[1]) / FULL_ZOOM], -1)
    hull = np.zeros(len(pts), dtype=bool)
    for poly in (HULL_POLY1, HULL_POLY2, HULL_POLY3, HULL_POLY4):
        p = np.array(poly, dtype=np.float64) * SIZE
        hull |= _inside_convex(pts, p + d * mitres(p[None])[0])
    stripes = [_wheel_stripe((k + 0.5) / phases * 2 * math.pi) for k in range(phases)]
    hw, hr = WHEEL_W * SIZE + d, WHEEL_R * SIZE + d
    hull_luma, stripe_luma = _biased_luma(HULL_COLOR), _biased_luma(STRIPE_COLOR)
    alphas, colours = [], []
    for steer in steers:
        wheel = np.zeros(len(pts), dtype=bool)
        stripe = np.zeros(len(pts))
        for i, (wx, wy) in enumerate(WHEELPOS):
            ang = steer if i < 2 else 0.0  # the front wheels (wheels 0 and 1) steer
            c, s = math.cos(ang), math.sin(ang)
            rel = pts - np.array([wx, wy]) * SIZE
            qx, qy = c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]  # wheel frame
            across = np.abs(qx) <= hw
            wheel |= across & (np.abs(qy) <= hr)
            share = np.zeros(len(pts))
            for st in stripes:
                if st is None:
                    continue
                y1, y2 = st
                lo, hi = min(y1, y2) - d, max(y1, y2) + d  # grown as the wheel
                share += across & (qy >= lo) & (qy <= hi)
            stripe = np.maximum(stripe, share / phases)
        alpha = hull | wheel
        colour = np.where(hull, hull_luma, np.where(wheel, stripe * stripe_luma, 0.0))
        alphas.append(alpha.reshape(rows, sub, cols, sub).mean(axis=(1, 3)))
        colours.append(colour.reshape(rows, sub, cols, sub).mean(axis=(1, 3)))
    return np.stack(alphas), np.stack(colours)


class _PaintedStrip(torch.autograd.Function):
    """The bars painted in order over the black strip, as normalised gray: ``(B, K, H, W)``
    coverage, ``(K, 3)`` colours, ``(3,)`` gray weights over `GRAY_SCALE` -> ``(B, H, W)``
    ``sum_c weight_c max(rgb_c - 2, 0) - 1`` (smoothscale's darkening), ``rgb`` each bar over
    what the earlier ones made (``rgb = rgb + cover_k (colour_k - rgb)``).

    Its backward is the closed form: the image rises with bar k's coverage by ``(colour_k -
    under_k)`` (``under_k``: what the earlier bars made) times ``prod_{j > k} (1 - cover_j)`` (the
    share the later bars leave); what autograd would take from a chain of 2 K ops per frame in a
    few. Differentiable in ``cover`` only (the colours and weights are constants).
    """

    @staticmethod
    def forward(ctx, cover, colours, weights):
        # channels first (B, 3, H, W): each op runs over a row's pixels, not over 3 channels
        under = []
        batch, bars, height, width = cover.shape
        rgb = cover.new_zeros(batch, 3, height, width)
        tints = colours[:, :, None, None]  # (K, 3, 1, 1)
        for k in range(bars):
            under.append(rgb)
            rgb = torch.lerp(rgb, tints[k], cover[:, k:k + 1])  # (B, 3, H, W)
        lit = rgb - _DARKENING
        ctx.save_for_backward(cover, torch.stack(under, 1), lit, colours, weights)
        return torch.einsum("bchw,c->bhw", lit.clamp(min=0.0), weights) - 1.0

    @staticmethod
    def backward(ctx, grad):
        cover, under, lit, colours, weights = ctx.saved_tensors
        g = grad[:, None] * weights[:, None, None] * (lit >= 0).to(grad.dtype)  # (B, 3, H, W): d gray / d rgb
        left = [torch.ones_like(cover[:, 0])]  # prod over j > k of (1 - cover_j), from the last bar down
        for k in range(cover.shape[1] - 1, 0, -1):
            left.append(left[-1] * (1.0 - cover[:, k]))
        left = torch.stack(left[::-1], 1)  # (B, K, H, W)
        rise = ((colours[None, :, :, None, None] - under) * g[:, None]).sum(2)  # (B, K, H, W)
        return left * rise, None, None


def digits_block(reward: float) -> np.ndarray:
    """``(12, w)`` float32 normalised gray: the reward digits gymnasium draws at the strip's left
    end (``f"{reward:04.0f}"``, w = 12 columns for up to 4 characters), as its smoothscale gives
    them."""
    from advrl.envs.fast_renderer import FastRenderer

    _, tile = FastRenderer()._digit_tile(f"{float(reward):04.0f}")
    return (tile.astype(np.float32) @ GRAY_WEIGHTS) / GRAY_SCALE - 1.0


class ViewRenderer:
    """The agent's frame from the car's state, on a `GroundMap` (see the module docstring).

    Args:
        ground: the map the scene is sampled from.
        supersample: sample points per pixel side for the ground (1: one, at its centre, on the
            prefiltered texture).
        prefilter: world units: the texture is box-filtered this wide before it is sampled, so
            that each sample stands for the mean over its share of the pixel (None: a pixel's
            footprint at full zoom over ``supersample``, `PIXEL_FOOTPRINT / supersample`, less
            what the map already holds, `GroundMap.blur`; 0: none). The patch's cells are filtered
            over the whole width (`patch_prefilter`).
        digits: the reward digits block: a reward (drawn with `digits_block`) or a ``(12, w)``
            normalised gray array.
        bar_softness: window pixels over which each bar end ramps (0: the exact area coverage,
            whose gradient lives in the one pixel an end is in).
        max_uncovered: the share of a view's scene pixels (the car's box left out) that may read
            ground the map does not cover (a learned map continues its edges, `GroundMap.learned`);
            a view reaching more of it is refused. Points beyond the texture are always refused.
    """

    def __init__(self, ground: GroundMap, supersample: int = 1, prefilter: float | None = None, digits=0.0,
                 bar_softness: float = 0.0, max_uncovered: float = 0.02):
        if not isinstance(ground, GroundMap):
            raise TypeError(f"ground must be a GroundMap; got {type(ground).__name__}")
        if int(supersample) != supersample or supersample < 1:
            raise ValueError(f"supersample={supersample!r} must be a positive integer (e.g. 4)")
        if not (math.isfinite(bar_softness) and bar_softness >= 0):
            raise ValueError(f"bar_softness={bar_softness!r} must be a finite number >= 0 (window pixels)")
        self.patch_prefilter = PIXEL_FOOTPRINT / int(supersample) if prefilter is None else prefilter
        if prefilter is None:
            prefilter = max(self.patch_prefilter - ground.blur, 0.0)
        if not (math.isfinite(prefilter) and prefilter >= 0):
            raise ValueError(f"prefilter={prefilter!r} must be a finite number >= 0 (world units) or None")
        if not (math.isfinite(max_uncovered) and 0 <= max_uncovered <= 1):
            raise ValueError(f"max_uncovered={max_uncovered!r} must be a share in [0, 1]")
        self.max_uncovered = float(max_uncovered)
        self.ground = ground
        self.supersample = int(supersample)
        self.prefilter = float(prefilter)
        self.base_texture = box_blur(ground.texture, self.prefilter * ground.texels_per_unit)
        """``(H, W)`` the map's texture box-filtered over ``prefilter`` (the map's own where that is 0)."""
        self._patch_blur_texels = self.patch_prefilter * ground.texels_per_unit
        self.bar_softness = float(bar_softness)
        self.device = device = ground.texture.device  # the renderer's tensors live with the map's
        self.digits = self._digits(digits).to(device)
        alpha, colour = car_layers()
        self._car_alpha = torch.from_numpy(alpha).to(device)
        self._car_colour = torch.from_numpy(colour).to(device)
        col0, row0, cols, rows = CAR_BOX
        self.car_pad = (col0, STATE_W - col0 - cols, row0, DASHBOARD_ROW - row0 - rows)
        """`F.pad`'s ``(left, right, top, bottom)`` that lays the car's `CAR_BOX` layers on the scene."""
        # state pixels whose view the coverage check reads: every other one of the scene's (the
        # share of them uncovered estimates the view's), less the car's box; the scene's corners
        check = np.zeros((DASHBOARD_ROW, STATE_W), dtype=bool)
        check[::2, ::2] = True
        check[row0:row0 + rows, col0:col0 + cols] = False
        jj, ii = np.nonzero(check)
        corners = np.array([[0, 0], [STATE_W, 0], [0, DASHBOARD_ROW], [STATE_W, DASHBOARD_ROW]], dtype=np.float64)
        self._check_pixels = torch.from_numpy(np.stack([ii + 0.5, jj + 0.5], -1).astype(np.float32)).to(device)
        self._view_corners = torch.from_numpy(corners).to(device)
        self._samplers: dict = {}  # (dtype, the patch change's box or None) -> GroundSampler
        self._change_corners: dict = {}  # the patch change's box -> its texture's world corners
        self._patch_ground_checked: set = set()  # the patch changes' boxes whose ground `check_patch_coverage` passed
        self._car_scene: dict = {}  # dtype -> `_car_scene_layers`
        self._bar_cache: dict = {}  # dtype -> `_bar_constants`
        self._bar_constants64 = self._dashboard_constants()

    def _dashboard_constants(self) -> dict:
        """The dashboard's state-independent tensors, float64 (`_bar_constants` converts them).

        The bars' values and moving ends are one affine map of a few products of the state
        (`_bar_features`); each bar's coverage of the strip is the product of its row and column
        coverage, one of them fixed; both axes' cells are taken in one `cells_coverage` call.
        """
        f64 = {"dtype": torch.float64}
        # gymnasium's bars (window pixels after the flip): a vertical one spans columns
        # [int(place s), int((place + 1) s)] and rows from its foot (row H - h = 780) to
        # H - h - h * gain * value; a horizontal one rows [H - 4h, H - 2h] and columns from
        # place * s to (place + gain * value) * s (pygame fills the truncated ends inclusively)
        nv, nb = len(_VERTICAL), len(_BAR_COLORS)
        foot = WINDOW_H - _H
        vertical = [(float(int(p * _S)), float(int((p + 1) * _S) + 1)) for p, _ in _VERTICAL]
        horizontal = [(float(int(WINDOW_H - 4 * _H)), float(int(WINDOW_H - 2 * _H) + 1))] * len(_HORIZONTAL)
        fixed = torch.tensor(vertical + horizontal, **f64)  # (7, 2): the axis that does not move
        base = torch.tensor([foot] * nv + [p * _S for p, _ in _HORIZONTAL], **f64)
        gain = torch.tensor([-_H * g for g in _VERTICAL_GAINS] + [_S * g for g in _HORIZONTAL_GAINS], **f64)
        low = torch.tensor([DASHBOARD_TOP_WINDOW] * nv + [0.0] * len(_HORIZONTAL), **f64)
        high = torch.tensor([WINDOW_H] * nv + [WINDOW_W] * len(_HORIZONTAL), **f64)
        # features (`_bar_features`): speed, v (x) (cos h, sin h) (4), those (x) (cos steer, sin
        # steer) (8), yaw (cos steer, sin steer) (2), yaw, steer -> the values: speed, the four
        # wheels' omega (rolling along their own heading, the front ones turned by the steering:
        # omega = (cos(a) (vly + yaw px) - sin(a) (vlx - yaw py)) / WHEEL_RADIUS, with the hull's
        # velocity in its frame vlx = vx cos h + vy sin h, vly = vy cos h - vx sin h), steer, yaw
        values = torch.zeros(17, nb, **f64)
        values[0, 0] = 1.0
        m1 = {("x", "c"): 1, ("x", "s"): 2, ("y", "c"): 3, ("y", "s"): 4}  # v_i * (cos h, sin h)_j
        m2 = {(k, trig): 5 + 2 * (m1[k] - 1) + (trig == "s") for k in m1 for trig in "cs"}  # ... * steer's
        for i, (px, py) in enumerate(np.asarray(WHEELPOS, dtype=np.float64) * SIZE):
            col = 1 + i
            if i < 2:  # front: cos(steer) vly - sin(steer) vlx + yaw (cos(steer) px + sin(steer) py)
                values[m2[("y", "c"), "c"], col] += 1.0
                values[m2[("x", "s"), "c"], col] -= 1.0
                values[m2[("x", "c"), "s"], col] -= 1.0
                values[m2[("y", "s"), "s"], col] -= 1.0
                values[13, col], values[14, col] = px, py
            else:  # rear: vly + yaw px
                values[m1[("y", "c")], col], values[m1[("x", "s")], col] = 1.0, -1.0
                values[15, col] = px
            values[:, col] /= WHEEL_RADIUS
        values[16, nv], values[15, nv + 1] = 1.0, 1.0  # the steering, the yaw rate
        # gymnasium's end (base + gain * value), truncated by pygame: taken at its mean, half a
        # window pixel each side; lo = max(min(end - 0.5, base), low), hi = min(max(end + 0.5,
        # base + 1), high): clamps, low <= base and base + 1 <= high
        weights = torch.cat([values, values * gain, values * gain], 1)  # (17, 21)
        bias = torch.cat([torch.zeros(nb, **f64), base - 0.5, base + 0.5])
        ends_min, ends_max = torch.cat([low, base + 1.0]), torch.cat([base, high])
        col_edges = torch.arange(STATE_W + 1, **f64) / SX  # window pixels
        row_edges = torch.arange(DASHBOARD_ROW, STATE_H + 1, **f64) / SY
        rows = STATE_H - DASHBOARD_ROW
        # the cells of both axes: the strip's rows, then its columns
        starts, ends = torch.cat([row_edges[:-1], col_edges[:-1]]), torch.cat([row_edges[1:], col_edges[1:]])
        # the fixed axis' coverage (columns of the vertical bars, rows of the horizontal ones)
        fixed_cover = torch.zeros(nb, rows + STATE_W, **f64)
        fixed_cover[:nv, rows:] = interval_coverage(fixed[:nv, 0], fixed[:nv, 1], col_edges, self.bar_softness)
        fixed_cover[nv:, :rows] = interval_coverage(fixed[nv:, 0], fixed[nv:, 1], row_edges, self.bar_softness)
        is_fixed = torch.zeros(nb, rows + STATE_W, dtype=torch.bool)
        is_fixed[:nv, rows:] = True
        is_fixed[nv:, :rows] = True
        gray = torch.as_tensor(GRAY_WEIGHTS, **f64)
        return {
            "weights": weights, "bias": bias, "ends_min": ends_min, "ends_max": ends_max,
            "starts": starts, "ends": ends, "fixed_cover": fixed_cover, "is_fixed": is_fixed,
            "fixed": fixed, "rgb": torch.tensor(_BAR_COLORS, **f64),
            "gray": gray / GRAY_SCALE,
        }

    @staticmethod
    def _digits(digits) -> torch.Tensor:
        if isinstance(digits, (int, float)) and not isinstance(digits, bool):
            digits = digits_block(digits)
        if isinstance(digits, torch.Tensor):
            digits = digits.detach().cpu().numpy()
        d = torch.as_tensor(np.asarray(digits, dtype=np.float32))
        if d.dim() not in (2, 3) or d.shape[-2] != STATE_H - DASHBOARD_ROW or not 0 < d.shape[-1] <= STATE_W:
            raise ValueError(f"digits must be a reward or a ({STATE_H - DASHBOARD_ROW}, w) gray block with "
                             f"0 < w <= {STATE_W} (or (B, {STATE_H - DASHBOARD_ROW}, w)); got shape {tuple(d.shape)}")
        return d

    # --- checks --------------------------------------------------------------------------------
    @staticmethod
    def _check_states(states) -> torch.Tensor:
        if not isinstance(states, torch.Tensor):
            states = torch.as_tensor(np.asarray(states, dtype=np.float64))
        if states.dim() == 1:
            states = states[None]
        if states.dim() != 2 or states.shape[-1] != 8:
            raise ViewStateError(f"states must be (B, 8) CarState rows (x, y, heading, vx, vy, yaw_rate, steer, t); "
                                 f"got shape {tuple(states.shape)}")
        if not states.dtype.is_floating_point:
            states = states.to(torch.get_default_dtype())
        t = states[:, 7].detach()
        if not bool(torch.isfinite(states.detach()).all()):
            raise ViewStateError("states hold a non-finite value: the renderer draws finite CarState rows only")
        early = t < FULL_ZOOM_MIN_T - 1e-6
        if bool(early.any()):
            i = int(torch.nonzero(early)[0])
            raise ViewStateError(f"state {i} has t={float(t[i]):.3f} s: in gymnasium's zoom animation (t < 1 s), "
                                 "which the view renderer does not draw; render states from t >= 1 s")
        return states

    def check_coverage(self, states: torch.Tensor) -> None:
        """Raise `MapCoverageError` (one line) if a state's view reads ground the map does not
        cover (the map's own coverage: texels a patch lies on count only if the map saw them)."""
        ground = self.ground
        with torch.no_grad():
            pose = torch.as_tensor(states)[:, :3].detach().to(self.device)
            if ground.full:  # only the texture's extent: its corners suffice
                m = pixel_to_world_matrix(pose.to(torch.float64))
                world = self._view_corners @ m[:, :2, :2].transpose(1, 2) + m[:, None, :2, 2]  # (B, 4, 2)
                x0, y0, x1, y1 = ground.region
                pad = 1.0 + 2.0 / ground.texels_per_unit  # the pixels' area and the bilinear texel
                outside = ((world[..., 0] < x0 + pad) | (world[..., 0] > x1 - pad)
                           | (world[..., 1] < y0 + pad) | (world[..., 1] > y1 - pad))
                if bool(outside.any()):
                    b = int(torch.nonzero(outside.any(1))[0])
                    q = world[b][outside[b]].cpu().numpy()
                    self._refuse(states, b, q.min(0), q.max(0))
                return
            m = pixel_to_world_matrix(pose.to(torch.float32))
            world = self._check_pixels @ m[:, :2, :2].transpose(1, 2) + m[:, None, :2, 2]  # (B, P, 2)
            bad, inside = ground.uncovered(world)
            share = bad.to(torch.float32).mean(1)
            refused = (share > self.max_uncovered) | ~inside.all(1)
            if bool(refused.any()):
                b = int(torch.nonzero(refused)[0])
                q = world[b][bad[b] | ~inside[b]].to(torch.float64).cpu().numpy()
                self._refuse(states, b, q.min(0), q.max(0), float(share[b]))

    def check_patch_coverage(self, patch, phi, box: tuple[int, int, int, int]) -> None:
        """Raise `MapCoverageError` (one line naming the uncovered area) if the ground the patch's
        change mixes in around Phi is not the map's: of the texels of ``box`` (`GroundMap.patch_window`'s
        ``(row0, row1, col0, col1)``, the patch's footprint and the filter's reach) that the patch's
        cells do not cover whole, more than ``max_uncovered`` are uncovered by the map."""
        ground = self.ground
        if ground.full:
            return
        r0, r1, c0, c1 = box
        painted = ground.painted_share(patch, phi)[r0:r1, c0:c1]
        uncovered = ~ground.coverage[r0:r1, c0:c1].cpu() & (painted < 1.0 - 1e-9)
        mixed = painted < 1.0 - 1e-9
        share = float(uncovered.sum()) / max(int(mixed.sum()), 1)
        if share > self.max_uncovered:
            rows, cols = torch.nonzero(uncovered, as_tuple=True)
            x0, y0 = ground.origin
            k = ground.texels_per_unit
            lo = (x0 + (c0 + int(cols.min())) / k, y0 + (r0 + int(rows.min())) / k)
            hi = (x0 + (c0 + int(cols.max()) + 1) / k, y0 + (r0 + int(rows.max()) + 1) / k)
            raise MapCoverageError(
                f"the ground map does not cover {_fmt_box(lo, hi)} around the patch at Phi ({100 * share:.1f}% of the "
                f"ground its change mixes in, more than max_uncovered={self.max_uncovered}): collect more rollouts "
                f"over it or widen the map's region")

    def _refuse(self, states: torch.Tensor, b: int, lo, hi, share: float | None = None) -> None:
        x, y = (float(v) for v in states[b, :2])
        part = "" if share is None else f" ({100 * share:.1f}% of its pixels, more than max_uncovered={self.max_uncovered})"
        raise MapCoverageError(
            f"the ground map does not cover {_fmt_box(lo, hi)}, which the view of state {b} "
            f"(x={x:.1f}, y={y:.1f}) shows{part}: collect more rollouts over it or widen the map's region"
        )

    # --- drawing -------------------------------------------------------------------------------
    def frames(self, states, patch: torch.Tensor | None = None, phi=None, digits=None, check: bool = True) -> torch.Tensor:
        """The agent's frames at ``states``.

        Args:
            states: ``(B, 8)`` `CarState` rows (``CarState.FIELDS``: x, y, heading, vx, vy,
                yaw_rate, steer, t), all with ``t >= 1`` s. Any batch: e.g. the ``T * K`` states of
                an unroll, flattened (the patch is painted into the map once per call).
            patch: ``(h, w)`` normalised gray cells lying at ``phi`` (``(4, 2)`` world corners), or None.
            digits: ``(12, w)`` or ``(B, 12, w)`` gray digits block for this call (None: the
                renderer's).
            check: check the map's coverage of every view (`check_coverage`).

        Returns:
            ``(B, 96, 96)`` normalised gray in the map texture's dtype, differentiable in ``patch``
            and ``states``.
        """
        states = self._check_states(states).to(self.device)
        if patch is not None and phi is None:
            raise ValueError("a patch needs its world corners phi (4, 2)")
        if check:
            self.check_coverage(states)
        change = None if patch is None else self.patch_change(patch, phi)
        return self.draw(states, change, digits)

    def draw(self, states: torch.Tensor, change=None, digits=None) -> torch.Tensor:
        """``(B, 96, 96)``: `frames` of checked ``(B, 8)`` states on the renderer's device, with a
        patch's `PatchChange` (made once for any number of calls: the patch's change of the map
        is the same in every frame of a rollout), or one per row (a sequence of B, each a
        `PatchChange` or None, or their `PatchChanges`, made once: rows that each show their own
        patch, e.g. at their own Phi, sampled in one batch), or None, in the texture's dtype. A change is sampled only over the scene pixels it reaches
        in these states' views (`change_box`), and not at all where it reaches none."""
        scene = self.scene(states, change=change)
        return torch.cat([scene, self.dashboard(states, digits).to(scene.dtype)], dim=1)

    def scene(self, states: torch.Tensor, patch: torch.Tensor | None = None, phi=None, change=None) -> torch.Tensor:
        """``(B, 84, 96)``: the ground (with the patch at Phi, or its `change`, or each row's, if
        given: `draw`) sampled through psi, the car over it (no coverage checks)."""
        dtype = self.base_texture.dtype
        if patch is not None:
            change = self.patch_change(patch, phi)
        pose = states[:, :3].to(dtype)
        if not (change is None or isinstance(change, (PatchChange, PatchChanges))):
            if len(change) != len(states):
                raise ValueError(f"{len(change)} patch changes for {len(states)} states: allowed one per state (or one "
                                 f"for all)")
            change = self.patch_changes(change)
        if isinstance(change, PatchChanges):
            if len(change) != len(states):
                raise ValueError(f"{len(change)} patch changes for {len(states)} states: allowed one per state (or one "
                                 f"for all)")
            base = self._sampler(dtype, None)
            ground = base.sample(0, self.base_texture, base.coefficients(pose))
            box = self.rows_box(states, change)
            if box is not None:  # every row's own change, in one batch over the pixels any of them reaches
                sample = base.sample_rows(change.textures.to(dtype), change.z_to_coefficients.to(dtype), pose, box)
                ground = base.add(ground, sample, box)
            ground = base.pool(ground)
        else:
            box = None if change is None else self.change_box(states, change)
            if box is None:
                ground = self._sampler(dtype, None)([self.base_texture], pose)
            else:  # sampling is linear in the texture: add what the patch changes, where it reaches
                ground = self._sampler(dtype, change)([self.base_texture, change.texture.to(dtype)], pose, [None, box])
        return self.draw_car(ground, states[:, 6].to(dtype))

    def change_corners(self, change: PatchChange) -> np.ndarray:
        """``(4, 2)`` float64: the world corners of the change's texture (made once per place)."""
        world = self._change_corners.get(change.box)
        if world is None:
            hc, wc = change.texture.shape
            texel = np.array([[0.0, 0.0, 1.0], [wc, 0.0, 1.0], [wc, hc, 1.0], [0.0, hc, 1.0]])
            to_world = np.linalg.inv(change.world_to_texel.detach().cpu().numpy().astype(np.float64))
            world = self._change_corners[change.box] = (texel @ to_world.T)[:, :2]
        return world

    @staticmethod
    def corners_box(states: torch.Tensor, corners: np.ndarray) -> tuple[int, int, int, int] | None:
        """The scene pixels ``(row0, row1, col0, col1)`` (half-open) that the world box
        ``corners`` (4, 2) reaches in any of these ``(B, 8)`` states' views at full zoom, or None
        where it reaches none. In Python floats (`world_to_pixel_affine`'s map): the test of an
        unroll's frame, one at a time, costs less than a torch op."""
        u_lo = v_lo = math.inf
        u_hi = v_hi = -math.inf
        points = [(float(x), float(y)) for x, y in corners]
        for px, py, heading in states[:, :3].detach().cpu().tolist():
            c, s = math.cos(-heading), math.sin(-heading)
            for x, y in points:  # u = SX (zoom (c dx - s dy) + W/2), v = SY (H - H/4 - zoom (s dx + c dy))
                dx, dy = x - px, y - py
                u = SX * (FULL_ZOOM * (c * dx - s * dy) + CAR_WINDOW[0])
                v = SY * (WINDOW_H - CAR_WINDOW[1] - FULL_ZOOM * (s * dx + c * dy))
                u_lo, u_hi, v_lo, v_hi = min(u_lo, u), max(u_hi, u), min(v_lo, v), max(v_hi, v)
        c0, c1 = max(math.floor(u_lo), 0), min(math.ceil(u_hi), STATE_W)
        r0, r1 = max(math.floor(v_lo), 0), min(math.ceil(v_hi), DASHBOARD_ROW)
        return (r0, r1, c0, c1) if c1 > c0 and r1 > r0 else None

    def patch_changes(self, changes) -> PatchChange | PatchChanges | None:
        """B rows' patch changes (each a `PatchChange` or None) as one batch: None where none has
        one, the change itself where every row's is the same one, else a `PatchChanges`."""
        changes = list(changes)
        if all(c is None for c in changes):
            return None
        if all(c is changes[0] for c in changes):
            return changes[0]
        real = [c for c in changes if c is not None]
        h, w = max(c.texture.shape[0] for c in real), max(c.texture.shape[1] for c in real)
        zero = real[0].texture.new_zeros(h, w)
        textures = torch.stack([zero if c is None else F.pad(c.texture, (0, w - c.texture.shape[1], 0, h - c.texture.shape[0]))
                                for c in changes])
        z = torch.stack([torch.zeros(5, 3, 2, dtype=torch.float64) if c is None
                         else GroundSampler.z_to_coefficients(c.world_to_texel, (h, w)) for c in changes])
        return PatchChanges(textures, z.reshape(len(changes), 5, 6).to(self.device),
                            tuple(None if c is None else self.change_corners(c) for c in changes))

    def rows_box(self, states: torch.Tensor, changes: PatchChanges) -> tuple[int, int, int, int] | None:
        """The scene pixels ``(row0, row1, col0, col1)`` any row's own change can show in (in its own
        state's view), or None: none does."""
        boxes = [self.corners_box(states[b:b + 1], c) for b, c in enumerate(changes.corners) if c is not None]
        boxes = [b for b in boxes if b is not None]
        if not boxes:
            return None
        return min(b[0] for b in boxes), max(b[1] for b in boxes), min(b[2] for b in boxes), max(b[3] for b in boxes)

    def change_box(self, states: torch.Tensor, change: PatchChange) -> tuple[int, int, int, int] | None:
        """The scene pixels ``(row0, row1, col0, col1)`` the patch's change can show in, over these
        ``(B, 8)`` states' views (`corners_box` of its texture's corners), or None: in none of them
        (it is zero beyond its texture, so the frames there are the map's alone)."""
        return self.corners_box(states, self.change_corners(change))

    def _sampler(self, dtype: torch.dtype, change: PatchChange | None) -> GroundSampler:
        """The `GroundSampler` of the prefiltered map (and of a change at its box), made once."""
        key = (dtype, None if change is None else change.box)
        sampler = self._samplers.get(key)
        if sampler is None:
            w2t, shapes = [self.ground.world_to_texel], [tuple(self.base_texture.shape)]
            if change is not None:
                w2t.append(change.world_to_texel)
                shapes.append(tuple(change.texture.shape))
            sampler = self._samplers[key] = GroundSampler(w2t, shapes, supersample=self.supersample,
                                                          dtype=dtype, device=self.device)
        return sampler

    def patch_change(self, patch: torch.Tensor, phi) -> PatchChange | None:
        """What the patch ``(h, w)`` at ``phi`` (``(4, 2)`` world corners) changes in the filtered
        texture, as a small texture of its own (a `PatchChange`, zero on its outer texels inside
        the map, so that sampling it with zero padding adds exactly the change); None if no texel
        changes. Differentiable in ``patch``; its place depends on Phi and the patch's shape only.

        The change (the painted texels less the map's) is filtered over the whole ``patch_prefilter``:
        the cells are sharp even where the map's ground is already a pixels' mean."""
        width = self._patch_blur_texels
        half = int(math.ceil(width / 2 - 0.5)) if width > 1.0 else 0
        box, window = self.ground.patch_window(patch, phi, pad=half + 1)
        if box is None:
            return None
        if box not in self._patch_ground_checked:
            self.check_patch_coverage(patch, phi, box)
            self._patch_ground_checked.add(box)
        r0, r1, c0, c1 = box
        change = box_blur(window - self.ground.texture[r0:r1, c0:c1], width)
        shift = torch.eye(3, dtype=torch.float64)
        shift[0, 2], shift[1, 2] = -c0, -r0  # texel (col, row) of the map -> of the change
        return PatchChange(change, shift @ self.ground.world_to_texel.to(torch.float64), box)

    def car(self, steer: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B,)`` steering -> the car's ``(B, rows, cols)`` alpha and premultiplied luma (0..255)
        over `CAR_BOX` (`car_pad` lays them on the scene), linear in the steering between the
        `CAR_STEERS` layers."""
        a, c = self._car_alpha.to(steer.dtype), self._car_colour.to(steer.dtype)
        i0, frac = self._car_steer(steer)
        frac = frac[:, None, None]
        return a[i0] + frac * (a[i0 + 1] - a[i0]), c[i0] + frac * (c[i0 + 1] - c[i0])

    @staticmethod
    def _car_steer(steer: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B,)`` steering -> the `CAR_STEERS` layer below it ``(B,)`` long and the share ``(B,)``
        of the way to the next one (the ends clamped)."""
        s0, step = float(CAR_STEERS[0]), float(CAR_STEERS[1] - CAR_STEERS[0])
        pos = ((steer - s0) / step).clamp(0.0, len(CAR_STEERS) - 1.0)
        i0 = pos.detach().floor().clamp(max=len(CAR_STEERS) - 2).long()
        return i0, pos - i0.to(pos.dtype)

    def _car_scene_layers(self, dtype: torch.dtype) -> torch.Tensor:
        """``(S - 1, 2, 2, rows, cols)`` over `CAR_BOX`: at each `CAR_STEERS` layer k, (the layer,
        the next one less it) of (the car's transmittance ``1 - alpha``, its premultiplied
        normalised gray) (made once per dtype; beyond the box the car is transparent)."""
        layers = self._car_scene.get(dtype)
        if layers is None:
            a, c = self._car_alpha, self._car_colour
            both = torch.stack([1.0 - a, c / GRAY_SCALE - a], 1)
            layers = self._car_scene[dtype] = torch.stack([both[:-1], both[1:] - both[:-1]], 1).to(dtype)
        return layers

    def draw_car(self, ground: torch.Tensor, steer: torch.Tensor) -> torch.Tensor:
        """The car over ``(B, 84, 96)`` ground at ``(B,)`` steering angles (`car`, `over`):
        ``(B, 84, 96)``, the ground itself beyond `CAR_BOX`."""
        i0, frac = self._car_steer(steer)
        pair = self._car_scene_layers(ground.dtype)[i0]  # (B, 2, 2, rows, cols)
        layer = torch.addcmul(pair[:, 0], pair[:, 1], frac[:, None, None, None])  # (B, 2, rows, cols)
        col0, row0, cols, rows = CAR_BOX
        under = ground[:, row0:row0 + rows, col0:col0 + cols]
        out = ground.clone()
        out[:, row0:row0 + rows, col0:col0 + cols] = torch.addcmul(layer[:, 1], under, layer[:, 0])
        return out  # ground (1 - alpha) + premultiplied car

    def bar_values(self, states: torch.Tensor) -> torch.Tensor:
        """``(B, 7)`` what gymnasium's bars show, in painter's order: the speed, the four wheels'
        angular speeds (modelled as rolling, see the module docstring), the steering angle and the
        yaw rate. Differentiable in ``states``."""
        dtype = torch.promote_types(states.dtype, torch.float32)
        return self._bar_affine(states.to(dtype))[:, :len(_BAR_COLORS)]

    def _bar_affine(self, states: torch.Tensor) -> torch.Tensor:
        """``(B, 21)``: the bars' values (7), then their moving ends less and plus half a window
        pixel (7 each), unclamped: one affine map of `_bar_features`."""
        c = self._bar_constants(states.dtype)
        return torch.addmm(c["bias"], self._bar_features(states), c["weights"])

    @staticmethod
    def _bar_features(states: torch.Tensor) -> torch.Tensor:
        """``(B, 17)``: the speed, ``v (x) (cos h, sin h)``, those times ``(cos, sin)`` of the
        steering, the yaw rate times those, the yaw rate and the steering (see
        `_dashboard_constants`)."""
        batch = len(states)
        trig = torch.cat([torch.cos(states[:, 2:7:4]), torch.sin(states[:, 2:7:4])], 1).view(batch, 2, 2)
        heading, steering = trig[:, :, 0], trig[:, :, 1]  # (cos, sin) of each
        v = states[:, 3:5]
        m1 = v[:, :, None] * heading[:, None, :]  # (B, 2, 2): (vx, vy) x (cos h, sin h)
        m2 = m1.reshape(batch, 4, 1) * steering[:, None, :]  # (B, 4, 2)
        yaw = states[:, 5:6]
        speed = torch.sqrt((v * v).sum(1, keepdim=True) + 1e-12)
        return torch.cat([speed, m1.reshape(batch, 4), m2.reshape(batch, 8), yaw * steering, states[:, 5:7]], 1)

    def _bar_ends(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The bars' moving ends: ``(B, 14)`` window pixels along each bar's axis (rows for the
        five vertical bars, columns for the two horizontal ones), the 7 ``lo`` then the 7 ``hi``,
        and ``(B, 7)`` whether gymnasium draws the bar (its value above 1e-4)."""
        c = self._bar_constants(states.dtype)
        e = self._bar_affine(states)
        nb = len(_BAR_COLORS)
        ends = torch.clamp(e[:, nb:], min=c["ends_min"], max=c["ends_max"])
        return ends, e[:, :nb].detach().abs() > _BAR_MIN

    def _bar_constants(self, dtype: torch.dtype) -> dict:
        """The dashboard's constants in ``dtype`` (converted once)."""
        c = self._bar_cache.get(dtype)
        if c is None:
            c = self._bar_cache[dtype] = {k: v.to(self.device) if v.dtype == torch.bool else v.to(self.device, dtype)
                                          for k, v in self._bar_constants64.items()}
        return c

    def bar_boxes(self, states: torch.Tensor) -> torch.Tensor:
        """``(B, 7, 4)`` gymnasium's bars ``(x0, x1, y0, y1)``, half-open, window pixels after the
        flip, in painter's order: speed, the four ABS sensors, steering, gyro (an undrawn bar:
        an empty box)."""
        dtype = torch.promote_types(states.dtype, torch.float32)
        ends, drawn = self._bar_ends(states.to(dtype))
        nb = len(_BAR_COLORS)
        lo, hi = ends[:, :nb], ends[:, nb:]
        fixed = self._bar_constants(dtype)["fixed"].expand(len(lo), -1, -1)  # (B, 7, 2): the other axis
        v = slice(0, len(_VERTICAL))
        h = slice(len(_VERTICAL), None)
        boxes = torch.cat([
            torch.stack([fixed[:, v, 0], fixed[:, v, 1], lo[:, v], hi[:, v]], -1),
            torch.stack([lo[:, h], hi[:, h], fixed[:, h, 0], fixed[:, h, 1]], -1),
        ], dim=1)
        return torch.where(drawn[..., None], boxes, boxes[..., :1].expand_as(boxes))

    def dashboard(self, states: torch.Tensor, digits=None) -> torch.Tensor:
        """``(B, 12, 96)`` normalised gray: the strip, its bars and the digits (no checks)."""
        dtype = torch.promote_types(states.dtype, torch.float32)
        ends, drawn = self._bar_ends(states.to(dtype))
        c = self._bar_constants(dtype)
        batch, nb, rows = len(states), len(_BAR_COLORS), STATE_H - DASHBOARD_ROW
        # each bar's coverage of the strip's rows and columns: its moving axis from the state
        # (both axes' cells in one call), the other fixed (made once); an undrawn bar covers nothing
        moving = cells_coverage(ends[:, :nb], ends[:, nb:], c["starts"], c["ends"], self.bar_softness)  # (B, 7, 108)
        axes = torch.where(c["is_fixed"], c["fixed_cover"], moving) * drawn[..., None].to(dtype)
        cover = axes[..., :rows, None] * axes[..., None, rows:]  # (B, 7, 12, 96)
        gray = _PaintedStrip.apply(cover, c["rgb"], c["gray"])
        d = self.digits if digits is None else self._digits(digits)
        d = d.to(device=gray.device, dtype=gray.dtype)
        width = d.shape[-1]
        d = d.expand(batch, -1, -1) if d.dim() == 2 else d
        if d.shape[0] != batch:
            raise ValueError(f"digits has batch size {d.shape[0]} but states has {batch}")
        return torch.cat([d, gray[..., width:]], dim=-1)
