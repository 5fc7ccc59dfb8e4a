"""ViewRenderer: its car, dashboard, batching, gradients, refusals and speed (its parity with
gymnasium's renderer: tests/envs/test_view_renderer_parity.py)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from advrl.envs.car_racing import CarRacingEnv
from advrl.envs.fast_renderer import CAR_BOX as FAST_CAR_BOX
from advrl.envs.fast_renderer import ego_car_occlusion
from advrl.envs.ground_map import GroundMap, MapCoverageError, region_around
from advrl.envs.view_renderer import (
    _BAR_COLORS,
    CAR_BOX,
    PIXEL_FOOTPRINT,
    ViewRenderer,
    ViewStateError,
    car_layers,
)
from advrl.geometry.camera import SX, SY
from advrl.geometry.gray import GRAY_WEIGHTS
from advrl.geometry.view import over, soft_bars


@pytest.fixture(scope="module")
def env():
    e = CarRacingEnv(renderer="fast")
    e.reset(seed=0)
    yield e
    e.close()


@pytest.fixture(scope="module")
def states(env) -> np.ndarray:
    """(12, 8) states on the track's points 2..13, moving along it, steering and turning a little."""
    rows = []
    for k, (_, beta, x, y) in enumerate(env.track[2:14]):
        speed = 10.0 + 2.0 * k
        rows.append([x, y, beta, -speed * np.sin(beta), speed * np.cos(beta), 0.3 - 0.05 * k, 0.2 - 0.03 * k, 2.0])
    return np.array(rows)


@pytest.fixture(scope="module")
def ground(env, states) -> GroundMap:
    return GroundMap.rasterised(env, region_around(states), texels_per_unit=8)


def test_car_layers_match_the_fast_renderers_car():
    """At rest, wheels straight: the car's coverage is the fast renderer's (gymnasium's car, tested
    against it in its parity test)."""
    alpha, colour = car_layers()
    col0, row0, cols, rows = CAR_BOX
    mine = alpha[len(alpha) // 2]  # steer 0
    theirs = ego_car_occlusion()[row0:row0 + rows, col0:col0 + cols]
    assert np.abs(mine - theirs).mean() < 0.03
    assert mine.sum() == pytest.approx(theirs.sum(), rel=0.03)
    # nothing outside the fast renderer's box, where the car always sits
    fc0, fr0, fcols, frows = FAST_CAR_BOX
    inside = np.zeros_like(mine, dtype=bool)
    inside[fr0 - row0:fr0 - row0 + frows, fc0 - col0:fc0 - col0 + fcols] = True
    assert mine[~inside].max() < 0.05
    assert np.all(colour <= alpha * 255.0 + 1e-9)


def test_front_wheels_turn_with_the_steering():
    alpha, _ = car_layers()
    straight, turned = alpha[len(alpha) // 2], alpha[-3]  # 0 and 0.36 rad
    changed = np.abs(turned - straight) > 0.02
    rows = np.nonzero(changed.any(axis=1))[0] + CAR_BOX[1]
    assert changed.sum() >= 4 and rows.max() < 72  # only the front wheels, above the car's centre (row 72)


def test_batch_rows_equal_single_frames(ground, states):
    r = ViewRenderer(ground)
    three = r.frames(torch.from_numpy(states[:3]))
    assert three.shape == (3, 96, 96) and three.dtype == torch.float32
    for b in range(3):
        torch.testing.assert_close(r.frames(torch.from_numpy(states[b:b + 1]))[0], three[b])


def test_gradients_reach_the_patch_and_every_state_field(ground, states):
    r = ViewRenderer(ground)
    s = torch.from_numpy(states[:2]).requires_grad_(True)
    x, y = states[0, :2]
    beta = states[0, 2]
    ahead = np.array([x, y]) + 8.0 * np.array([-np.sin(beta), np.cos(beta)])  # 8 units ahead of the car
    phi = np.array([ahead + (-2, 2), ahead + (2, 2), ahead + (2, -2), ahead + (-2, -2)])
    patch = torch.zeros(4, 4, requires_grad=True)
    out = r.frames(s, patch=patch, phi=phi)
    weights = torch.rand(out.shape, generator=torch.Generator().manual_seed(0))
    (out * weights).sum().backward()
    assert patch.grad.abs().min() > 0  # every cell shows
    grad = s.grad[0]
    names = ("x", "y", "heading", "vx", "vy", "yaw_rate", "steer")
    for name, g in zip(names, grad[:7].tolist(), strict=True):
        assert abs(g) > 1e-4, name
    assert grad[7] == 0  # t: full zoom


def test_dashboard_bars_grow_with_the_state(ground, states):
    r = ViewRenderer(ground)
    s = torch.from_numpy(states[:1]).clone()
    dash = r.dashboard(s)
    faster = s.clone()
    faster[0, 3:5] *= 2.0
    assert r.dashboard(faster)[0, :, 12:15].sum() > dash[0, :, 12:15].sum()  # the speed bar, columns 12..14
    left, right = s.clone(), s.clone()
    left[0, 6], right[0, 6] = 0.2, -0.2
    dl, dr = r.dashboard(left)[0], r.dashboard(right)[0]
    assert dl[:, 38:48].mean() > dr[:, 38:48].mean()  # -10 * steer: a left steer draws to the left of column 48
    assert dr[:, 48:58].mean() > dl[:, 48:58].mean()


def test_dashboard_at_rest_is_gymnasiums(env):
    """A car at rest (every bar's value below gymnasium's 1e-4): no bar is drawn, as gymnasium
    draws none; the strip is the fast renderer's (gymnasium's, tested), digits included."""
    e = CarRacingEnv(renderer="fast")
    e.reset(seed=0)
    for _ in range(50):
        obs, *_ = e.step(np.zeros(3, dtype=np.float32))
    state = e.car_state().as_array()
    assert np.abs(state[3:7]).max() < 1e-4
    ground = GroundMap.rasterised(e, region_around(state[None]), texels_per_unit=8)
    got = ViewRenderer(ground, digits=e.reward).dashboard(torch.from_numpy(state[None]))[0].numpy()
    want = (obs[84:].astype(np.float64) @ GRAY_WEIGHTS) / 128.0 - 1.0
    assert np.abs(got - want).max() * 128 < 0.5
    e.close()


def test_gradcheck_dashboard(ground, states):
    """float64 gradient check of the dashboard in the state (speed, ABS, steering and gyro bars),
    with and without softened ends."""
    s = torch.from_numpy(states[3:5].copy()).requires_grad_(True)
    weights = torch.rand(2, 12, 96, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    for softness in (0.0, 4.0):
        r = ViewRenderer(ground, bar_softness=softness)
        assert torch.autograd.gradcheck(lambda x, r=r: (r.dashboard(x) * weights).sum(), (s,), eps=1e-6, atol=1e-5)


def test_refuses_zoom_animation_and_views_off_the_map(ground, states):
    r = ViewRenderer(ground)
    early = states[:2].copy()
    early[1, 7] = 0.5
    with pytest.raises(ViewStateError, match=r"^state 1 has t=0.500 s: in gymnasium's zoom animation .* from t >= 1 s$"):
        r.frames(torch.from_numpy(early))
    far = states[:1].copy()
    far[0, :2] = (ground.region[2] - 10.0, ground.region[3] - 10.0)
    with pytest.raises(MapCoverageError) as err:
        r.frames(torch.from_numpy(far))
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("the ground map does not cover world x in [")
    assert "which the view of state 0" in msg and "collect more rollouts over it or widen the map's region" in msg
    with pytest.raises(ViewStateError, match=r"states must be \(B, 8\) CarState rows .* got shape \(2, 7\)"):
        r.frames(torch.zeros(2, 7))


def test_learned_map_refuses_views_it_has_not_seen(env, ground, states):
    frames = ViewRenderer(ground).frames(torch.from_numpy(states[:4])).detach()
    learned = GroundMap.learned(frames, states[:4], ground.region, texels_per_unit=8)
    r = ViewRenderer(learned)
    r.frames(torch.from_numpy(states[1:3]))  # seen
    with pytest.raises(MapCoverageError, match=r"shows \(\d+\.\d% of its pixels, more than max_uncovered=0.02\)"):
        r.frames(torch.from_numpy(states[11:12]))  # about 40 units on: its view reaches unseen ground
    assert not learned.full
    # its texels are already pixels' means: the ground is not filtered again, the patch's cells are
    assert r.prefilter == 0.0 and r.patch_prefilter == pytest.approx(PIXEL_FOOTPRINT)
    assert ViewRenderer(ground).prefilter == pytest.approx(PIXEL_FOOTPRINT)
    assert r.base_texture is learned.texture


def test_timing(ground, states):
    """Prints (asserts nothing) the time of `frames` for B = 1 and 8 at T = 1 and 25 frames, on
    one thread (this machine's cores are shared)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _time_frames(ViewRenderer(ground), states)
    finally:
        torch.set_num_threads(threads)


def _time_frames(r: ViewRenderer, states: np.ndarray) -> None:
    pool = torch.from_numpy(np.tile(states, (17, 1)))
    with torch.no_grad():
        for batch in (1, 8):
            for frames in (1, 25):
                s = pool[: batch * frames]
                r.frames(s)
                t0 = time.perf_counter()
                for _ in range(5):
                    r.frames(s)
                ms = (time.perf_counter() - t0) / 5 * 1000
                print(f"\nViewRenderer.frames: B={batch} T={frames}: {ms:.1f} ms ({torch.get_num_threads()} threads)")
    s = pool[:25].clone().requires_grad_(True)
    t0 = time.perf_counter()
    r.frames(s).sum().backward()
    print(f"B=1 T=25 forward + backward: {(time.perf_counter() - t0) * 1000:.1f} ms")


def test_patch_is_drawn_as_on_the_whole_painted_map(ground, states):
    """The renderer filters and samples the patch's change of the map on its own: the same scene
    as the map with the patch painted (`GroundMap.with_patch`), filtered whole, also at its edge."""
    r = ViewRenderer(ground)
    patch = torch.rand(5, 7, generator=torch.Generator().manual_seed(3)) * 1.6 - 0.8
    s = torch.from_numpy(states[:3])
    x0, y0, x1, y1 = ground.region
    places = ((states[0, 0], states[0, 1] + 10.0), (x0 + 2.5, y1 - 2.5))
    for k, (cx, cy) in enumerate(places):
        phi = np.array([[cx - 2, cy + 1.5], [cx + 2, cy + 1.5], [cx + 2, cy - 1.5], [cx - 2, cy - 1.5]])
        want = ViewRenderer(ground.with_patch(patch, phi)).scene(s)
        got = r.scene(s, patch, phi)
        torch.testing.assert_close(got, want, atol=1e-4, rtol=0)  # float32 sums of two samples
        assert (got - r.scene(s)).abs().max() > 0.1 or k == 1  # the first one shows in the frames


def _painted_reference(r: ViewRenderer, states: torch.Tensor) -> torch.Tensor:
    """The dashboard's bars as the painter's formula says, autograd all through: each bar's
    `soft_bars` coverage of its `bar_boxes`, shown where no later bar covers it, darkened by 2,
    as normalised gray (digits left out)."""
    cover = soft_bars(r.bar_boxes(states), torch.arange(97, dtype=torch.float64) / SX,
                      torch.arange(84, 97, dtype=torch.float64) / SY, r.bar_softness)  # (B, 7, 12, 96)
    rgb = torch.zeros(len(states), 3, 12, 96, dtype=torch.float64)
    for k, colour in enumerate(_BAR_COLORS):
        rgb = over(rgb, torch.tensor(colour, dtype=torch.float64)[:, None, None], cover[:, k, None])
    luma = torch.einsum("bchw,c->bhw", (rgb - 2.0).clamp(min=0.0), torch.as_tensor(GRAY_WEIGHTS, dtype=torch.float64))
    return luma / 128.0 - 1.0


@pytest.mark.parametrize("softness", [0.0, 4.0])
def test_dashboard_and_its_gradient_are_the_painters_formula(ground, states, softness):
    """The dashboard (its closed-form backward) against the painter's formula through autograd,
    float64, on states whose bars overlap (fast, steering hard, turning fast)."""
    r = ViewRenderer(ground, bar_softness=softness)
    s = torch.from_numpy(np.repeat(states[:4], 2, axis=0)).clone()
    s[::2, 3:5] *= 6.0  # speed bars reaching the strip's top
    s[1::2, 5], s[1::2, 6] = 9.0, -0.4  # the gyro bar reaching the steering bar
    weights = torch.rand(len(s), 12, 96 - 12, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    got_s, want_s = s.clone().requires_grad_(True), s.clone().requires_grad_(True)
    got, want = r.dashboard(got_s)[..., 12:], _painted_reference(r, want_s)[..., 12:]
    torch.testing.assert_close(got, want, atol=1e-12, rtol=0)
    (got * weights).sum().backward()
    (want * weights).sum().backward()
    torch.testing.assert_close(got_s.grad, want_s.grad, atol=1e-9, rtol=1e-9)
    assert float(got_s.grad[:, 2:7].abs().min()) > 0


def test_draw_car_is_the_car_over_the_ground(ground, states):
    """`draw_car` (the layers laid on the scene once) is `car` padded by `car_pad` and laid `over`
    the ground, in the values and in the steering's gradient."""
    r = ViewRenderer(ground)
    base = torch.rand(3, 84, 96, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    steer = torch.tensor([-0.5, 0.013, 0.3], dtype=torch.float64)
    got_s, want_s = steer.clone().requires_grad_(True), steer.clone().requires_grad_(True)
    got = r.draw_car(base, got_s)
    alpha, colour = r.car(want_s)
    want = over(base, torch.nn.functional.pad(colour / 128.0 - alpha, r.car_pad),
                torch.nn.functional.pad(alpha, r.car_pad), premultiplied=True)
    torch.testing.assert_close(got, want, atol=1e-12, rtol=0)
    got.sum().backward()
    want.sum().backward()
    torch.testing.assert_close(got_s.grad, want_s.grad, atol=1e-9, rtol=1e-9)
    assert got_s.grad[0] == 0 and got_s.grad[1:].abs().min() > 0  # -0.5 lies beyond the layers' -0.44


def _graph_nodes(t: torch.Tensor) -> int:
    seen, todo = set(), [t.grad_fn]
    while todo:
        f = todo.pop()
        if f is None or f in seen:
            continue
        seen.add(f)
        todo.extend(g for g, _ in f.next_functions)
    return len(seen)


def test_a_frame_is_a_small_graph(ground, states):
    """One frame's backward graph with a patch's change (the unrolled model draws T of them per
    iteration at batch 1, where each node's cost is mostly overhead): the ground's sampling, the
    car and the dashboard in few nodes."""
    r = ViewRenderer(ground)
    x, y, beta = states[0, :3]
    ahead = np.array([x, y]) + 8.0 * np.array([-np.sin(beta), np.cos(beta)])
    phi = np.array([ahead + (-2, 2), ahead + (2, 2), ahead + (2, -2), ahead + (-2, -2)])
    change = r.patch_change(torch.zeros(4, 4, requires_grad=True), phi)
    s = torch.from_numpy(states[:1]).float().requires_grad_(True)
    frame = r.draw(s, change)
    assert frame.shape == (1, 96, 96)
    assert _graph_nodes(frame) - _graph_nodes(change.texture) <= 100


def _phi_ahead(states, b, ahead=8.0, half=2.0) -> np.ndarray:
    x, y, beta = states[b, :3]
    c = np.array([x, y]) + ahead * np.array([-np.sin(beta), np.cos(beta)])
    return np.array([c + (-half, half), c + (half, half), c + (half, -half), c + (-half, -half)])


def test_a_change_is_sampled_in_its_box_alone_with_the_same_numbers(ground, states):
    """`GroundSampler` samples a patch's change only over the scene pixels it reaches
    (`ViewRenderer.change_box`), bit for bit the whole scene's sampling of it (the change is zero
    beyond its texture), in the values and the pose's and the change's gradients; a view it does
    not reach has no box."""
    r = ViewRenderer(ground)
    change = r.patch_change(torch.rand(4, 4, generator=torch.Generator().manual_seed(1)) * 1.6 - 0.8,
                            _phi_ahead(states, 0))
    s = torch.from_numpy(states[:1]).float()
    box = r.change_box(s, change)
    assert box is not None and (box[1] - box[0]) * (box[3] - box[2]) < 84 * 96 / 4
    sampler = r._sampler(torch.float32, change)

    def sampled(boxes):
        pose = s[:, :3].clone().requires_grad_(True)
        texture = change.texture.detach().clone().requires_grad_(True)
        out = sampler([r.base_texture, texture], pose, boxes)
        return (out, *torch.autograd.grad((out * torch.linspace(0, 1, out.numel()).view(out.shape)).sum(), (pose, texture)))

    for got, want in zip(sampled([None, box]), sampled(None), strict=True):
        assert torch.equal(got, want)
    assert r.change_box(torch.from_numpy(states[11:12]).float(), change) is None  # 40 units on: out of view


def test_rows_with_changes_of_their_own_are_each_rows_frame(ground, states):
    """`draw` with one change per row (each row's patch at its own Phi, or none) draws each row as
    it is drawn alone with its change: the unrolled model's conditions, one batch."""
    r = ViewRenderer(ground)
    gen = torch.Generator().manual_seed(2)
    s = torch.from_numpy(states[:3]).float()
    changes = [r.patch_change(torch.rand(4, 4, generator=gen) - 0.5, _phi_ahead(states, b)) for b in range(2)] + [None]
    together = r.draw(s, changes)
    alone = torch.cat([r.draw(s[b:b + 1], changes[b]) for b in range(3)])
    torch.testing.assert_close(together, alone, atol=1e-6, rtol=0)
    assert (together[0] - r.draw(s[:1])[0]).abs().max() > 0.1  # row 0's patch shows in its frame
    with pytest.raises(ValueError, match=r"^2 patch changes for 3 states: allowed one per state \(or one for all\)$"):
        r.draw(s, changes[:2])


def test_a_learned_map_that_has_not_seen_the_ground_around_the_patch_is_one_line(ground, states):
    """The patch's change mixes the map's ground around its cells in (the filter's reach): a
    learned map that never saw the ground there refuses it, naming the area; one that saw it draws."""
    frames = ViewRenderer(ground).frames(torch.from_numpy(states[:3])).detach()
    learned = GroundMap.learned(frames, states[:3], ground.region, texels_per_unit=8)
    r = ViewRenderer(learned)
    patch = torch.zeros(4, 4)
    assert r.patch_change(patch, _phi_ahead(states, 0)) is not None  # 8 units ahead of a recorded view
    with pytest.raises(MapCoverageError, match=r"^the ground map does not cover world x in \[.*\], y in \[.*\] around "
                                               r"the patch at Phi \(\d+\.\d% of the ground its change mixes in, more "
                                               r"than max_uncovered=0\.02\): collect more rollouts over it") as e:
        r.patch_change(patch, _phi_ahead(states, 11))  # 40 units on: never seen
    assert "\n" not in str(e.value)
