"""psi against the simulator: the warped mask must land where gymnasium's renderer draws a rectangle.

World-fixed magenta rectangles are appended to ``env.unwrapped.road_poly`` of an
``advrl/CarRacing-v0`` env with ``renderer="gymnasium"`` (gymnasium's own pygame drawing,
1000x800 window smooth-scaled to 96x96). A waypoint-following controller with a weaving steer
drives past them; for every frame the observation returned by ``env.step`` is compared with the
mask that `patch_corners_pixels` + `warp_patch` predict from ``car_state()`` (pose and ``t``).

Rendered coverage of a pixel: the observation is compared with a second gymnasium render of the
same state without the rectangles (``alpha`` = projection of ``obs - background`` on
``magenta - background``); a pixel is "magenta" when ``alpha > 0.5``, i.e. more than half
covered, which is what ``mask > 0.5`` means for the warp. The dashboard rows (>= 84) are ignored.
"""

from __future__ import annotations

import math
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from gymnasium.envs.box2d.car_dynamics import HULL_POLY1, HULL_POLY2, HULL_POLY3, HULL_POLY4, SIZE  # noqa: E402
from gymnasium.envs.box2d.car_racing import BORDER, TRACK_WIDTH  # noqa: E402

import advrl  # noqa: E402, F401  (registers advrl/CarRacing-v0)
from advrl.geometry import (  # noqa: E402
    CAR_PIXEL,
    GYMNASIUM_FILL_GROW,
    patch_corners_pixels,
    warp_patch,
    world_to_pixel,
)

MAGENTA = np.array([255.0, 0.0, 255.0])
DASHBOARD_ROW = 84  # rows >= 84 hold the indicators
MIN_PIXELS = 30  # a rectangle is "in view" when at least this many pixels are rendered magenta
MIN_IOU = 0.9
PATCH_HW = (30, 25)  # the paper's 25 wide x 30 tall patch
NEIGHBOURHOOD = 3  # px around a rectangle's predicted mask that count as its rendered pixels


def _rect_beside_road(track, idx, side, size=(15.0, 18.0), aligned=True, gap=2.0):
    """4 world corners of a rectangle beside the road at waypoint ``idx`` (side +1 / -1).

    ``aligned``: edges along / across the road; otherwise axis-aligned in the world, as the
    paper's rectangles. Corner order: patch top-left, top-right, bottom-right, bottom-left.
    """
    _, beta, x, y = track[idx % len(track)]
    across = np.array([math.cos(beta), math.sin(beta)])  # road's lateral direction
    along = np.array([-math.sin(beta), math.cos(beta)])  # road's direction of travel
    w, h = size
    centre = np.array([x, y]) + side * across * (TRACK_WIDTH + BORDER + gap + w / 2)
    if aligned:
        ex, ey = across * w / 2, along * h / 2
    else:
        ex, ey = np.array([w / 2, 0.0]), np.array([0.0, h / 2])
    return np.stack([centre - ex + ey, centre + ex + ey, centre + ex - ey, centre - ex - ey])


def _place_rects(track, n, first=7, every=12, min_apart=50.0):
    """``n`` rectangles beside the road from waypoint ``first`` on, alternating sides, sizes and
    orientations, each at least ``min_apart`` world units from the others and clear of the road."""
    pts = np.array([(p[2], p[3]) for p in track])
    sizes = [(15.0, 18.0), (16.0, 15.0), (18.0, 15.0), (17.0, 16.0)]
    rects, idx, side = [], first, +1
    while len(rects) < n:
        for s in (side, -side):
            rect = _rect_beside_road(track, idx, s, sizes[len(rects) % 4], aligned=len(rects) % 2 == 0)
            centre = rect.mean(0)
            clear_of_road = np.linalg.norm(pts - centre, axis=1).min() > TRACK_WIDTH + BORDER + 7.0
            apart = all(np.linalg.norm(r.mean(0) - centre) > min_apart for r in rects)
            if clear_of_road and apart:
                rects.append(rect)
                side = -s
                break
        idx += every if len(rects) and np.allclose(rects[-1], rect) else 1
    return rects


def _controller(env, idx_hint, step):
    """Follow the track's waypoints a few ahead, with a weaving steer; returns (action, idx)."""
    u = env.unwrapped
    cs = u.car_state()
    pts = np.array([(p[2], p[3]) for p in u.track])
    n = len(pts)
    window = (idx_hint + np.arange(-5, 15)) % n
    idx = int(window[np.argmin(np.linalg.norm(pts[window] - [cs.x, cs.y], axis=1))])
    tx, ty = pts[(idx + 5) % n]
    fx, fy = -math.sin(cs.heading), math.cos(cs.heading)  # car forward
    dx, dy = tx - cs.x, ty - cs.y
    err = math.atan2(fx * dy - fy * dx, fx * dx + fy * dy)  # > 0: target on the left
    # Weave (yaw rates up to ~2 rad/s) in alternate 70-step phases, plain waypoint following between.
    weave = 0.5 * math.sin(2 * math.pi * step / 70.0) if (step // 70) % 2 else 0.0
    steer = float(np.clip(-2.0 * err + weave, -1.0, 1.0))
    gas = 0.25 if cs.speed < 28.0 else 0.0
    return np.array([steer, gas, 0.0]), idx


def _rendered_coverage(obs, background):
    """Per-pixel magenta coverage estimate in [~0, ~1] from the two renders (96, 96)."""
    obs = obs.astype(np.float64)
    bg = background.astype(np.float64)
    direction = MAGENTA - bg
    denom = np.maximum((direction**2).sum(-1), 1.0)
    return ((obs - bg) * direction).sum(-1) / denom


def _predicted_masks(rects, cs, grow_window_px=GYMNASIUM_FILL_GROW):
    """(R, 96, 96) warped masks, one per rectangle, for the car state ``cs``."""
    pose = torch.tensor([[cs.x, cs.y, cs.heading]], dtype=torch.float64).expand(len(rects), 3)
    t = torch.full((len(rects),), cs.t, dtype=torch.float64)
    corners = patch_corners_pixels(torch.as_tensor(np.stack(rects)), pose, t, grow_window_px=grow_window_px)
    _, mask = warp_patch(torch.zeros((1, 1) + PATCH_HW, dtype=torch.float64), corners)
    return mask[:, 0]


def _iou(a, b):
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def _drive_and_compare(seed, n_rects, n_steps, stride_after_zoom=2):
    """Drive past the rectangles; per compared frame, a record per rectangle and one for the frame.

    Per rectangle k, only the pixels within ``NEIGHBOURHOOD`` px of its predicted mask are compared
    (so that the other rectangles in view do not count); the whole-frame record compares the union
    of all predicted masks with all rendered magenta pixels.
    """
    env = gym.make("advrl/CarRacing-v0", renderer="gymnasium")
    try:
        env.reset(seed=seed)
        u = env.unwrapped
        assert u.renderer == "gymnasium"
        rects = _place_rects(u.track, n_rects)
        base_poly = list(u.road_poly)
        rect_poly = [([tuple(c) for c in r], tuple(int(c) for c in MAGENTA)) for r in rects]
        u.road_poly = base_poly + rect_poly
        per_rect, frames = [], []
        idx = 0
        for step in range(n_steps):
            action, idx = _controller(env, idx, step)
            obs, _, terminated, truncated, _ = env.step(action)  # gymnasium's render, rectangles in
            if terminated or truncated:
                break
            cs = u.car_state()
            if cs.t >= 1.0 and step % stride_after_zoom:
                continue
            u.road_poly = base_poly  # the same state, drawn by gymnasium without the rectangles
            background = u._render("state_pixels")
            u.road_poly = base_poly + rect_poly
            rendered = _rendered_coverage(obs, background)[:DASHBOARD_ROW] > 0.5
            masks = _predicted_masks(rects, cs)
            near = (
                F.max_pool2d(
                    (masks > 0.5).double()[:, None], 2 * NEIGHBOURHOOD + 1, stride=1, padding=NEIGHBOURHOOD
                )[:, 0].numpy()[:, :DASHBOARD_ROW]
                > 0
            )
            predicted = masks.numpy()[:, :DASHBOARD_ROW] > 0.5
            exact = _predicted_masks(rects, cs, grow_window_px=0.0).numpy()[:, :DASHBOARD_ROW] > 0.5
            info = dict(step=step, t=cs.t, yaw_rate=cs.yaw_rate, speed=cs.speed)
            for k in range(len(rects)):
                rendered_k = rendered & near[k]
                per_rect.append(
                    dict(
                        info,
                        rect=k,
                        n_rendered=int(rendered_k.sum()),
                        n_predicted=int(predicted[k].sum()),
                        iou=_iou(rendered_k, predicted[k]),
                        iou_exact=_iou(rendered_k, exact[k]),
                        n_exact=int(exact[k].sum()),
                    )
                )
            predicted_all = predicted.any(0)
            frames.append(
                dict(
                    info,
                    n_rendered=int(rendered.sum()),
                    n_predicted=int(predicted_all.sum()),
                    n_rendered_far=int((rendered & ~near.any(0)).sum()),
                    iou=_iou(rendered, predicted_all),
                )
            )
        return per_rect, frames
    finally:
        env.close()


@pytest.fixture(scope="module")
def comparison():
    # Seed 0's first waypoints: rectangles on both sides, along the road and axis-aligned, the first
    # ones in view during the zoom animation of the first simulated second.
    return _drive_and_compare(seed=0, n_rects=8, n_steps=330, stride_after_zoom=2)


def test_car_is_at_48_72():
    pose = torch.tensor([[220.4, -52.2, -0.3], [0.0, 0.0, 2.0]], dtype=torch.float64)
    uv = world_to_pixel(pose[:, None, :2], pose, t=torch.tensor([1.5, 0.3], dtype=torch.float64))
    assert torch.allclose(uv, torch.tensor(CAR_PIXEL, dtype=torch.float64).expand(2, 1, 2))
    assert CAR_PIXEL == (48.0, 72.0)


def test_car_hull_is_drawn_where_psi_puts_it():
    """The car's own hull, drawn by gymnasium in (0.8, 0, 0), spans the pixels psi gives its polygons."""
    env = gym.make("advrl/CarRacing-v0", renderer="gymnasium")
    try:
        env.reset(seed=1)
        u = env.unwrapped
        hull_local = (
            np.array([p for poly in (HULL_POLY1, HULL_POLY2, HULL_POLY3, HULL_POLY4) for p in poly]) * SIZE
        )
        checked = 0
        for step in range(150):
            obs, *_ = env.step(np.array([0.6 * math.sin(step / 6.0), 0.2, 0.0]))
            cs = u.car_state()
            if cs.t < 1.0:  # the car is only a few pixels wide during the zoom animation
                continue
            c, s_ = math.cos(cs.heading), math.sin(cs.heading)
            world = np.array([cs.x, cs.y]) + hull_local @ np.array([[c, -s_], [s_, c]]).T
            uv = world_to_pixel(
                torch.as_tensor(world), torch.tensor([[cs.x, cs.y, cs.heading]]), torch.tensor([cs.t])
            )[0].numpy()
            # The camera turns with the car: it is always drawn upright around (48, 72).
            win = obs[58:84, 40:57].astype(int)
            # More than half covered by the hull (0.8, 0, 0) over grey road or dark wheels.
            hull = win[..., 0] - np.maximum(win[..., 1], win[..., 2]) > 0.5 * 204
            rows, cols = np.nonzero(hull)
            rows, cols = rows + 58, cols + 40
            assert abs(rows.min() - uv[:, 1].min()) <= 1.0 and abs(rows.max() + 1 - uv[:, 1].max()) <= 1.0, (
                step
            )
            assert abs(cols.min() - uv[:, 0].min()) <= 1.0 and abs(cols.max() + 1 - uv[:, 0].max()) <= 1.0, (
                step
            )
            assert abs((cols + 0.5).mean() - CAR_PIXEL[0]) <= 0.3, step
            checked += 1
        assert checked >= 90
    finally:
        env.close()


def _summary(name, recs, key="iou"):
    def stats(sub):
        ious = np.array([r[key] for r in sub])
        return f"{len(sub)} (min {ious.min():.3f}, mean {ious.mean():.3f})" if len(sub) else "0"

    print(
        f"{name}: all {stats(recs)}; t < 1 s {stats([r for r in recs if r['t'] < 1])}; "
        f"turning |yaw rate| > 0.3 {stats([r for r in recs if abs(r['yaw_rate']) > 0.3])}; "
        f"straight |yaw rate| < 0.1 {stats([r for r in recs if abs(r['yaw_rate']) < 0.1])}"
    )


def test_psi_matches_gymnasium_renderer(comparison):
    per_rect, frames = comparison
    in_view = [r for r in per_rect if r["n_rendered"] >= MIN_PIXELS]
    print()
    for r in in_view:
        print(
            f"  step {r['step']:3d} t={r['t']:.2f}s yaw={r['yaw_rate']:+.2f} v={r['speed']:5.1f} rect {r['rect']} "
            f"rendered={r['n_rendered']:4d} predicted={r['n_predicted']:4d} IoU={r['iou']:.3f} "
            f"(exact outline: {r['n_exact']:4d} px, IoU={r['iou_exact']:.3f})"
        )
    poses = {r["step"] for r in in_view}
    print(
        f"{len(frames)} frames compared, {len(poses)} poses with a rectangle in view (>= {MIN_PIXELS} px), "
        f"{len({r['step'] for r in in_view if r['t'] < 1})} of them with t < 1 s"
    )
    _summary(f"per rectangle, grown {GYMNASIUM_FILL_GROW} window px (default)", in_view)
    _summary("per rectangle, exact outline", in_view, key="iou_exact")
    bias = np.mean([r["n_rendered"] - r["n_predicted"] for r in in_view])
    bias_exact = np.mean([r["n_rendered"] - r["n_exact"] for r in in_view])
    print(f"mean rendered - predicted pixels: {bias:+.2f} (grown), {bias_exact:+.2f} (exact outline)")
    # Printed only: a frame of the zoom animation can hold several rectangles of a few pixels each.
    _summary("whole frame (union)", [f for f in frames if f["n_rendered"] >= MIN_PIXELS])
    assert len(poses) >= 50
    assert sum(r["t"] < 1.0 for r in in_view) >= 10
    assert sum(abs(r["yaw_rate"]) > 0.3 for r in in_view) >= 20
    assert sum(abs(r["yaw_rate"]) < 0.1 for r in in_view) >= 20
    bad = [r for r in in_view if r["iou"] < MIN_IOU]
    assert not bad, f"{len(bad)} (pose, rectangle) pairs below IoU {MIN_IOU}: {bad[:5]}"
    assert np.mean([r["iou"] for r in in_view]) >= 0.98
    assert abs(bias) <= 1.5  # gymnasium's fill is reproduced, no systematic size error
    # The exact outline is close too (gymnasium only draws it about half a window pixel larger).
    assert np.mean([r["iou_exact"] for r in in_view]) >= 0.97
    # Nothing is rendered magenta away from where psi puts the rectangles, and vice versa.
    assert max(f["n_rendered_far"] for f in frames) <= 2
    for r in per_rect:
        if r["n_rendered"] == 0:
            assert r["n_predicted"] <= 2, r
