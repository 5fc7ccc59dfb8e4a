"""Properties of `advrl.geometry` (camera, warp, composite, frame stacks), checked with hypothesis."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from advrl.geometry import (
    FULL_ZOOM,
    GRAY_HI,
    GRAY_LO,
    GYMNASIUM_FILL_GROW,
    camera_zoom,
    composite,
    grow_polygon,
    patch_corners_pixels,
    patch_frame_stack,
    pixel_to_world,
    warp_patch,
    world_to_pixel,
)
from advrl.geometry.patch import (
    RENDER_SUPERSAMPLE,
    cell_scale,
    dashboard_occlusion,
    drawn_patch,
)

SETTINGS = settings(max_examples=25, deadline=None)
DT = torch.float64

poses = st.tuples(st.floats(-300, 300), st.floats(-300, 300), st.floats(-2 * math.pi, 2 * math.pi))
times = st.floats(0.05, 3.0)
# A rectangle drawn in the 96x96 state (u0, v0, width, height, rotation), kept away from the edges.
pixel_rects = st.tuples(
    st.floats(15, 60), st.floats(12, 55), st.floats(10, 22), st.floats(10, 22), st.floats(-0.5, 0.5)
)
seeds = st.integers(0, 2**31 - 1)


def _pixel_rect(u0, v0, w, h, rot):
    """(4, 2) pixel corners of a (rotated) w x h rectangle whose centre is (u0 + w/2, v0 + h/2)."""
    c = torch.tensor([u0 + w / 2, v0 + h / 2], dtype=DT)
    half = torch.tensor([[-w, -h], [w, -h], [w, h], [-w, h]], dtype=DT) / 2
    r = torch.tensor([[math.cos(rot), -math.sin(rot)], [math.sin(rot), math.cos(rot)]], dtype=DT)
    return c + half @ r.T


def _world_rect_in_view(pose, t, prect):
    """World corners of a rectangle that the camera at (pose, t) sees at pixel rectangle prect."""
    return pixel_to_world(_pixel_rect(*prect), torch.tensor([pose], dtype=DT), torch.tensor([t], dtype=DT))[0]


def _frames(rng, *shape):
    return GRAY_LO + (GRAY_HI - GRAY_LO) * torch.rand(*shape, generator=rng, dtype=DT)


# --- camera ------------------------------------------------------------------------------------
def test_zoom_animation():
    t = torch.tensor([0.0, 0.5, 1.0, 2.0], dtype=DT)
    assert torch.allclose(camera_zoom(t), torch.tensor([0.6, 0.3 + 8.1, 16.2, 16.2], dtype=DT))
    assert camera_zoom(None) == FULL_ZOOM == pytest.approx(16.2)
    assert camera_zoom(0.25) == pytest.approx(0.45 + 4.05)


def test_car_forward_is_up_and_left_is_left():
    # heading 0 faces world +y: a point ahead is above the car (smaller row), +x is to the right.
    pose = torch.tensor([[10.0, 20.0, 0.0]], dtype=DT)
    uv = world_to_pixel(torch.tensor([[10.0, 21.0], [11.0, 20.0]], dtype=DT), pose)[0]
    assert torch.allclose(uv[0], torch.tensor([48.0, 72.0 - FULL_ZOOM * 0.12], dtype=DT))
    assert torch.allclose(uv[1], torch.tensor([48.0 + FULL_ZOOM * 0.096, 72.0], dtype=DT))
    # heading pi/2 (turned left, facing world -x): a point at world -x is straight ahead.
    pose = torch.tensor([[10.0, 20.0, math.pi / 2]], dtype=DT)
    uv = world_to_pixel(torch.tensor([[9.0, 20.0]], dtype=DT), pose)[0, 0]
    assert torch.allclose(uv, torch.tensor([48.0, 72.0 - FULL_ZOOM * 0.12], dtype=DT))


@SETTINGS
@given(poses, times, st.lists(st.tuples(st.floats(-500, 500), st.floats(-500, 500)), min_size=1, max_size=6))
def test_pixel_to_world_inverts_world_to_pixel(pose, t, pts):
    pose = torch.tensor([pose], dtype=DT)
    pts = torch.tensor(pts, dtype=DT)
    tt = torch.tensor([t], dtype=DT)
    back = pixel_to_world(world_to_pixel(pts, pose, tt), pose, tt)[0]
    assert torch.allclose(back, pts, atol=1e-8)


def test_dtype_and_device_follow_inputs():
    pose = torch.tensor([[1.0, 2.0, 0.3]], dtype=torch.float32)
    assert world_to_pixel(torch.zeros(3, 2), pose).dtype == torch.float32
    patch = torch.zeros(1, 1, 5, 5, dtype=torch.float32)
    warped, mask = warp_patch(
        patch, torch.tensor([[[10, 10], [20, 10], [20, 20], [10, 20]]], dtype=torch.float32)
    )
    assert warped.dtype == mask.dtype == torch.float32
    if torch.cuda.is_available():  # pragma: no cover - no GPU in CI
        out = patch_frame_stack(
            torch.zeros(1, 2, 96, 96, device="cuda"),
            patch.cuda(),
            torch.zeros(4, 2, device="cuda"),
            torch.zeros(1, 2, 3, device="cuda"),
            torch.ones(1, 2, device="cuda"),
        )
        assert out.device.type == "cuda"


@SETTINGS
@given(st.floats(-0.5, 3.0), st.floats(-math.pi, math.pi), st.booleans(), st.floats(2, 30), st.floats(2, 30))
def test_grow_polygon_offsets_every_edge(d, rot, clockwise, w, h):
    rect = _pixel_rect(0.0, 0.0, w, h, rot)
    if clockwise:
        rect = rect.flip(0)
    grown = grow_polygon(rect[None], torch.tensor([d], dtype=DT))[0]
    sides = (torch.roll(grown, -1, 0) - grown).norm(dim=-1)
    expected = torch.tensor([w, h, w, h], dtype=DT) + 2 * d  # reversed order: (3-2, 2-1, 1-0, 0-3)
    assert torch.allclose(sides, expected, atol=1e-9)
    assert torch.allclose(grown.mean(0), rect.mean(0), atol=1e-9)


def test_default_grow_is_half_a_window_pixel():
    pose = torch.tensor([[0.0, 0.0, 0.0]], dtype=DT)
    rect = torch.tensor([[-5.0, 10.0], [5.0, 10.0], [5.0, 0.0], [-5.0, 0.0]], dtype=DT)
    exact = patch_corners_pixels(rect, pose, grow_window_px=0.0)[0]
    grown = patch_corners_pixels(rect, pose)[0]
    assert GYMNASIUM_FILL_GROW == 0.5
    step = torch.tensor([0.5 * 0.096, 0.5 * 0.12], dtype=DT)  # half a window pixel, in state pixels
    signs = torch.tensor([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=DT)  # corner 0 is top-left
    assert torch.allclose(grown - exact, signs * step, atol=1e-9)


# --- warp and convention ------------------------------------------------------------------------
def test_mask_half_threshold_is_pixel_centres_inside():
    # An axis-aligned rectangle [10, 40) x [20, 50) in continuous pixels covers exactly the pixels
    # of columns 10..39 and rows 20..49; mask = 0.5 on its edges.
    corners = torch.tensor([[[10.0, 20.0], [40.0, 20.0], [40.0, 50.0], [10.0, 50.0]]], dtype=DT)
    for hw in [(30, 25), (30, 30), (25, 36), (7, 11)]:
        _, mask = warp_patch(torch.zeros((1, 1) + hw, dtype=DT), corners)
        expected = torch.zeros(96, 96, dtype=torch.bool)
        expected[20:50, 10:40] = True
        got = mask[0, 0] > 0.5
        if hw == (7, 11):  # a patch pixel spans > 2 state pixels: the 4 corner pixels drop below 0.5
            for r, c in [(20, 10), (20, 39), (49, 10), (49, 39)]:
                assert 0.3 < float(mask[0, 0, r, c]) < 0.5
                got[r, c] = True
        assert torch.equal(got, expected), hw
        assert torch.allclose(
            mask[0, 0, 35, [9, 10, 39, 40]].sum(), torch.tensor(2.0, dtype=DT)
        )  # 0.5 on edges
    # Same-size patch: one patch pixel per state pixel, so the warp copies it exactly.
    patch = torch.rand(1, 1, 30, 30, dtype=DT)
    warped, mask = warp_patch(patch, corners)
    assert torch.allclose(warped[0, 0, 20:50, 10:40], patch[0, 0], atol=1e-9)
    assert torch.allclose(mask[0, 0, 20:50, 10:40], torch.ones(30, 30, dtype=DT), atol=1e-9)


@SETTINGS
@given(st.floats(-1, 0.99), st.floats(-1, 0.99), pixel_rects)
def test_composite_is_an_alpha_blend(frame_value, patch_value, prect):
    # A uniform patch over a uniform frame: every pixel is frame + mask * (patch - frame), the
    # edges included (the warped patch is not premultiplied by the mask).
    corners = _pixel_rect(*prect)[None]
    warped, mask = warp_patch(torch.full((1, 1, 30, 25), patch_value, dtype=DT), corners)
    frames = torch.full((1, 1, 96, 96), frame_value, dtype=DT)
    out = composite(frames, warped, mask)
    assert torch.allclose(out, frames + mask * (patch_value - frame_value), atol=1e-9)


def test_patch_orientation_follows_corner_order():
    # Corner 0 = patch top-left: a patch with a bright top-left pixel lights the pixel at corner 0.
    patch = torch.zeros(1, 1, 4, 4, dtype=DT)
    patch[0, 0, 0, 0] = 1.0
    corners = torch.tensor([[[40.0, 30.0], [40.0, 10.0], [20.0, 10.0], [20.0, 30.0]]], dtype=DT)  # rotated
    warped, _ = warp_patch(patch, corners)
    row, col = divmod(int(warped[0, 0].argmax()), 96)
    assert 35 <= col < 40 and 25 <= row < 30


@SETTINGS
@given(poses, times, pixel_rects, st.sampled_from([(30, 25), (6, 9), (1, 1)]))
def test_mask_within_unit_interval(pose, t, prect, hw):
    rect = _world_rect_in_view(pose, t, prect)
    corners = patch_corners_pixels(rect, torch.tensor([pose], dtype=DT), torch.tensor([t], dtype=DT))
    _, mask = warp_patch(torch.zeros((1, 1) + hw, dtype=DT), corners)
    assert mask.shape == (1, 1, 96, 96)
    assert float(mask.min()) >= 0.0 and float(mask.max()) <= 1.0 + 1e-9
    assert float(mask.max()) > 0.5  # the rectangle is in view


@SETTINGS
@given(seeds, st.floats(-5, 5), st.floats(-5, 5))
def test_composite_stays_in_range(seed, p_lo, p_hi):
    rng = torch.Generator().manual_seed(seed)
    frames = _frames(rng, 2, 1, 96, 96)
    warped = p_lo + (p_hi - p_lo) * torch.rand(2, 1, 96, 96, generator=rng, dtype=DT)
    mask = torch.rand(2, 1, 96, 96, generator=rng, dtype=DT)
    out = composite(frames, warped, mask)
    assert float(out.min()) >= GRAY_LO and float(out.max()) <= GRAY_HI
    out = composite(frames * 0.25, warped, mask, lo=-0.5, hi=0.5)
    assert float(out.min()) >= -0.5 and float(out.max()) <= 0.5


@SETTINGS
@given(poses, times, seeds, st.floats(1000, 5000), st.floats(0, 2 * math.pi))
def test_rectangle_out_of_view_leaves_frames_unchanged(pose, t, seed, dist, bearing):
    # >= 1000 world units away: out of the view even at the widest zoom of t >= 0.05 s (1.4).
    assert dist * float(camera_zoom(t)) > 1300
    rng = torch.Generator().manual_seed(seed)
    stack = _frames(rng, 1, 4, 96, 96)
    cx, cy = pose[0] + dist * math.cos(bearing), pose[1] + dist * math.sin(bearing)
    rect = torch.tensor([[cx, cy], [cx + 16, cy], [cx + 16, cy - 18], [cx, cy - 18]], dtype=DT)
    poses_ = torch.tensor(pose, dtype=DT).expand(1, 4, 3)
    patch = torch.rand(1, 1, 30, 25, generator=rng, dtype=DT) * 4 - 2
    out, mask = patch_frame_stack(
        stack, patch, rect, poses_, torch.full((1, 4), t, dtype=DT), return_mask=True
    )
    assert torch.equal(out, stack)
    assert float(mask.abs().max()) == 0.0


@SETTINGS
@given(poses, times, pixel_rects, seeds)
def test_gradients_reach_patch_and_pose(pose, t, prect, seed):
    rng = torch.Generator().manual_seed(seed)
    rect = _world_rect_in_view(pose, t, prect)
    stack = torch.full((1, 2, 96, 96), -0.6, dtype=DT)
    patch = (0.3 + 0.2 * torch.rand(1, 1, 8, 8, generator=rng, dtype=DT)).requires_grad_(True)
    pose_t = torch.tensor(pose, dtype=DT).expand(1, 2, 3).clone().requires_grad_(True)
    out = patch_frame_stack(stack, patch, rect, pose_t, torch.full((1, 2), t, dtype=DT))
    weights = torch.rand(out.shape, generator=rng, dtype=DT)
    (out * weights).sum().backward()
    assert patch.grad is not None and float(patch.grad.abs().sum()) > 0
    assert pose_t.grad is not None and torch.isfinite(pose_t.grad).all()
    assert float(pose_t.grad[..., 0].abs().min()) > 0  # d/dx of each frame's pose
    assert float(pose_t.grad[..., 2].abs().min()) > 0  # and of the heading


@SETTINGS
@given(st.lists(st.tuples(poses, times), min_size=2, max_size=4), pixel_rects, seeds)
def test_batch_equals_per_pose(pose_times, prect, seed):
    rng = torch.Generator().manual_seed(seed)
    b, k = 2, len(pose_times)
    # Rectangle in view of the first pose; shared by the whole batch.
    rect = _world_rect_in_view(pose_times[0][0], pose_times[0][1], prect)
    poses_ = torch.tensor([[p for p, _ in pose_times]] * b, dtype=DT)
    poses_[1] += torch.tensor([1.5, -2.0, 0.1], dtype=DT)
    times_ = torch.tensor([[t for _, t in pose_times]] * b, dtype=DT)
    stack = _frames(rng, b, k, 96, 96)
    patch = torch.rand(b, 1, 30, 25, generator=rng, dtype=DT) * 2 - 1
    out = patch_frame_stack(stack, patch, rect, poses_, times_)
    for i in range(b):
        for j in range(k):
            one = patch_frame_stack(
                stack[i : i + 1, j : j + 1],
                patch[i : i + 1],
                rect,
                poses_[i : i + 1, j : j + 1],
                times_[i : i + 1, j : j + 1],
            )
            assert torch.allclose(out[i, j], one[0, 0], atol=1e-10)
            # the renderer's formation, spelled out: the drawn patch, area-averaged cells, the
            # dashboard over it
            corners = patch_corners_pixels(rect, poses_[i, j][None], times_[i, j][None])
            scale = cell_scale(rect, camera_zoom(times_[i, j][None]))
            warped, mask = warp_patch(drawn_patch(patch[i : i + 1]), corners, supersample=RENDER_SUPERSAMPLE,
                                      cell_scale=scale)
            occ = dashboard_occlusion(dtype=DT)
            assert torch.allclose(
                out[i, j], composite(stack[i, j][None, None], warped, mask, occlusion=occ)[0, 0], atol=1e-10
            )
    # A shared (1, 1, h, w) patch and per-sample (B, 4, 2) rectangles broadcast the same way.
    out_shared = patch_frame_stack(stack, patch[:1], rect.expand(b, 4, 2), poses_, times_)
    assert torch.allclose(out_shared[0], out[0], atol=1e-10)


# --- validation ---------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(3, 2), (5, 2), (4, 3), (2, 3, 2), (2, 4, 3), (4,), (1, 2, 4, 2)])
def test_bad_rectangle_shapes_raise(shape):
    pose = torch.zeros(2, 3)
    with pytest.raises(ValueError, match=str(shape).replace("(", r"\(").replace(")", r"\)")):
        patch_corners_pixels(torch.zeros(shape), pose)
    with pytest.raises(ValueError, match=str(shape).replace("(", r"\(").replace(")", r"\)")):
        patch_frame_stack(
            torch.zeros(2, 4, 96, 96), torch.zeros(1, 1, 5, 5), torch.zeros(shape), torch.zeros(2, 4, 3)
        )


def test_bad_corners_and_mismatched_batches_raise():
    patch = torch.zeros(1, 1, 5, 5)
    with pytest.raises(ValueError, match=r"\(2, 3, 2\)"):
        warp_patch(patch, torch.zeros(2, 3, 2))
    with pytest.raises(ValueError, match="batch size 3"):
        warp_patch(torch.zeros(3, 1, 5, 5), torch.zeros(2, 4, 2))
    with pytest.raises(ValueError, match="batch size 3"):
        patch_corners_pixels(torch.zeros(3, 4, 2), torch.zeros(2, 3))
    stack = torch.zeros(2, 4, 96, 96)
    with pytest.raises(ValueError, match=r"\(3, 4, 3\)"):
        patch_frame_stack(stack, patch, torch.zeros(4, 2), torch.zeros(3, 4, 3))
    with pytest.raises(ValueError, match="batch size 3"):
        patch_frame_stack(stack, torch.zeros(3, 1, 5, 5), torch.zeros(4, 2), torch.zeros(2, 4, 3))
    with pytest.raises(ValueError, match="batch size 3"):
        patch_frame_stack(stack, patch, torch.zeros(3, 4, 2), torch.zeros(2, 4, 3))
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        patch_frame_stack(stack, patch, torch.zeros(4, 2), torch.zeros(2, 4, 3), torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"\(2, 4\)"):
        world_to_pixel(torch.zeros(2, 4), torch.zeros(2, 3))  # (N, 2) expected
    with pytest.raises(ValueError, match="batch size 3"):
        world_to_pixel(torch.zeros(3, 5, 2), torch.zeros(2, 3))
