"""A patch on the ground: drawn by the renderers under the car and the dashboard, and the attack's
composite against gymnasium's own rendering of the same patch at the same states.

A car drives past a patch beside the road (and, in one test, over it). At each state the frame is
rendered by gymnasium's renderer without and with the patch on the ground; the composite
(`patch_frame_stack`: the renderer's pixel-formation model, with the frame's occlusion) of the
same patch on the clean frame is compared with the physically drawn one inside the patch's
bounding box (scene rows).
"""

from __future__ import annotations

import math
import os
import types

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

import advrl  # noqa: E402, F401
from advrl.envs import ENV_ID, register_envs  # noqa: E402
from advrl.envs.car_racing import CarRacingEnv  # noqa: E402
from advrl.envs.ground_patch import GroundPatchError, cell_quads  # noqa: E402
from advrl.envs.wrappers import GroundPatch  # noqa: E402
from advrl.geometry.camera import DASHBOARD_ROW  # noqa: E402
from advrl.geometry.gray import rgb_to_gray  # noqa: E402
from advrl.geometry.patch import patch_frame_stack  # noqa: E402

HW = (25, 30)


def _phi_beside_road(track, i, side=1.0, gap=1.0):
    """An 18 x 15 rectangle beside the road at waypoint i (rows along the road, top edge ahead)."""
    _, beta, x, y = track[i]
    across = np.array([math.cos(beta), math.sin(beta)]) * side
    along = np.array([-math.sin(beta), math.cos(beta)])
    c = np.array([x, y]) + across * (6.67 + 1.0 + gap + 7.5)
    return np.stack([c + 9 * along - 7.5 * across, c + 9 * along + 7.5 * across,
                     c - 9 * along + 7.5 * across, c - 9 * along - 7.5 * across])


def _drive(env, steps, steer=lambda k: 0.0):
    for k in range(steps):
        cs = env.car_state()
        env.step(np.array([steer(k), 0.2 if cs.speed < 25 else 0.0, 0.0]))
        yield env.car_state()


def _compare(patch, phi, seed=2, steps=120, on_fast_frames=False):
    """Drive past phi; per state: composite vs gymnasium's physical rendering. Returns the
    absolute differences (gray levels) in the patch's boxes and the count of occluded pixels
    (occlusion 1) the composite changed."""
    env = CarRacingEnv(renderer="gymnasium")
    env.reset(seed=seed)
    fast = CarRacingEnv(renderer="fast") if on_fast_frames else None
    diffs, touched, frames = [], 0, 0
    p = torch.as_tensor(patch, dtype=torch.float32)[None, None]
    for cs in _drive(env, steps):
        if cs.t < 1.0:
            continue
        env.clear_ground_patch()
        clean = env._render("state_pixels")
        if fast is not None:  # the attack's frames: the fast renderer's, of the same state
            from advrl.envs.fast_renderer import FastRenderer

            fast = fast if isinstance(fast, FastRenderer) else FastRenderer()
            clean = fast.render(env)
        env.set_ground_patch(patch, phi)
        physical = env._render("state_pixels")
        env.clear_ground_patch()
        occ = env.occlusion()
        gray = torch.from_numpy(rgb_to_gray(clean))[None, None]
        pose = torch.tensor([[[cs.x, cs.y, cs.heading]]])
        out, mask = patch_frame_stack(gray, p, torch.as_tensor(phi, dtype=torch.float32), pose,
                                      torch.tensor([[cs.t]]), occlusion=torch.from_numpy(occ)[None, None],
                                      return_mask=True)
        m = mask[0, 0].numpy()
        if (m > 0).sum() < 30:
            continue
        rows, cols = np.nonzero(m > 0)
        r0, r1, c0, c1 = rows.min(), min(rows.max() + 1, DASHBOARD_ROW), cols.min(), cols.max() + 1
        if r1 <= r0:
            continue
        o = out[0, 0].numpy()
        diffs.append((np.abs(o - rgb_to_gray(physical)) * 128)[r0:r1, c0:c1].ravel())
        touched += int((o != gray[0, 0].numpy())[occ >= 1.0].sum())
        frames += 1
    env.close()
    assert frames >= 20, frames
    return np.concatenate(diffs), touched


def _random_patch(seed=0, binary=False):
    rng = np.random.default_rng(seed)
    if binary:
        return np.where(rng.random(HW) < 0.5, -0.9, 0.9).astype(np.float32)
    return rng.uniform(-0.9, 0.9, size=HW).astype(np.float32)


@pytest.mark.parametrize("binary", [False, True], ids=["uniform", "black_white"])
def test_composite_matches_gymnasiums_rendering_of_the_patch(binary):
    env = CarRacingEnv(renderer="gymnasium")
    env.reset(seed=2)
    phi = _phi_beside_road(env.track, 12)
    env.close()
    d, touched = _compare(_random_patch(1, binary), phi)
    assert d.mean() <= (4.0 if binary else 2.5), d.mean()  # measured: 3.8 and 2.4
    assert (d <= 16).mean() >= 0.97, (d <= 16).mean()
    assert touched == 0


def test_composite_on_the_fast_renderers_frames_matches_too():
    env = CarRacingEnv(renderer="gymnasium")
    env.reset(seed=2)
    phi = _phi_beside_road(env.track, 12)
    env.close()
    d, touched = _compare(_random_patch(2), phi, on_fast_frames=True)
    assert d.mean() <= 2.5, d.mean()
    assert (d <= 16).mean() >= 0.97
    assert touched == 0


def _slow_draw(self, env, zoom, translation, angle):
    """The patch's cells through gymnasium's own CarRacing._draw_colored_polygon, one call each."""
    for quad, color in zip(self.cells.tolist(), self.colors, strict=True):
        env._draw_colored_polygon(env.surf, quad, color, zoom, translation, angle)


def test_the_gymnasium_drawing_is_gymnasiums_own_polygon_path_to_the_pixel():
    env = CarRacingEnv(renderer="gymnasium")
    env.reset(seed=3)
    phi = _phi_beside_road(env.track, 10)
    env.set_ground_patch(_random_patch(3), phi)
    gp = env.ground_patch
    differing = drawn = 0
    for cs in _drive(env, 90, steer=lambda k: 0.3 * math.sin(k / 8)):
        if cs.t < 0.3:
            continue
        ours = env._render("state_pixels")
        gp.draw_gymnasium = types.MethodType(_slow_draw, gp)
        theirs = env._render("state_pixels")
        del gp.draw_gymnasium
        differing += not np.array_equal(ours, theirs)
        env.clear_ground_patch()
        drawn += not np.array_equal(ours, env._render("state_pixels"))
        env.ground_patch = gp
    env.close()
    assert drawn >= 20  # the patch was in view
    assert differing == 0


@pytest.mark.parametrize("renderer", ["gymnasium", "fast"])
def test_the_car_and_the_dashboard_cover_the_patch(renderer):
    """A patch the car drives over: where the car or the dashboard covers a pixel wholly, the
    frame is the clean one; under the patch elsewhere it is not."""
    env = CarRacingEnv(renderer=renderer)
    env.reset(seed=2)
    for _ in _drive(env, 70):
        pass
    cs = env.car_state()
    # a patch on the road ahead of the car, so that it drives over it
    fwd = np.array([-math.sin(cs.heading), math.cos(cs.heading)])
    left = np.array([-fwd[1], fwd[0]])
    c = np.array([cs.x, cs.y]) + 12 * fwd
    phi = np.stack([c + 9 * fwd - 5 * left, c + 9 * fwd + 5 * left, c - 9 * fwd + 5 * left, c - 9 * fwd - 5 * left])
    patch = np.full(HW, 0.9, dtype=np.float32)
    under_car, shown = 0, 0
    for _ in _drive(env, 25):
        env.clear_ground_patch()
        clean = env._render("state_pixels").astype(int)
        env.set_ground_patch(patch, phi)
        drawn = env._render("state_pixels").astype(int)
        occ = env.occlusion()
        changed = np.abs(drawn - clean).max(-1) > 0
        assert not changed[DASHBOARD_ROW:].any()
        car = occ[:DASHBOARD_ROW] >= 0.999
        assert not changed[:DASHBOARD_ROW][car].any()
        under_car += int((occ[:DASHBOARD_ROW] > 0).sum() > 0 and changed[60:80, 40:56].any())
        shown += int(changed.any())
    env.close()
    assert shown >= 20 and under_car >= 5  # it was drawn, around the car too


def test_occlusion_is_the_cars_coverage_and_the_dashboard():
    env = CarRacingEnv(renderer="fast")
    env.reset(seed=2)
    for _ in _drive(env, 60):
        pass
    occ = env.occlusion()
    assert occ.shape == (96, 96) and occ.dtype == np.float32
    assert (occ[DASHBOARD_ROW:] == 1).all()
    car = occ[:DASHBOARD_ROW]
    rows, cols = np.nonzero(car > 0)
    assert 60 <= rows.min() and rows.max() <= 80 and 40 <= cols.min() and cols.max() <= 56  # around (48, 72)
    assert (car >= 0.99).sum() >= 2 and 15 <= car.sum() <= 60  # a hull a few pixels across, partly covered
    # gymnasium's renderer gives the same occlusion (the car's geometry is the state's)
    g = CarRacingEnv(renderer="gymnasium")
    g.reset(seed=2)
    for _ in _drive(g, 60):
        pass
    np.testing.assert_allclose(g.occlusion(), occ)
    g.close()
    env.close()


def test_fast_renderer_draws_the_patch_like_gymnasium():
    g, f = CarRacingEnv(renderer="gymnasium"), CarRacingEnv(renderer="fast")
    g.reset(seed=2)
    f.reset(seed=2)
    phi = _phi_beside_road(g.track, 12)
    patch = _random_patch(4)
    g.set_ground_patch(patch, phi)
    f.set_ground_patch(patch, phi)
    diffs = []
    for _ in range(100):
        a = np.array([0.0, 0.2 if g.car_state().speed < 25 else 0.0, 0.0])
        g.step(a)
        f.step(a)  # the same actions: the same physics
        if g.car_state().t < 1.0:
            continue
        a = rgb_to_gray(g._render("state_pixels")) * 128
        b = rgb_to_gray(f._render("state_pixels")) * 128
        diffs.append(np.abs(a - b)[:DASHBOARD_ROW])
    g.close()
    f.close()
    d = np.stack(diffs)
    assert d.mean() < 1.5  # whole scene, patch included
    assert (d <= 16).mean() > 0.99


def test_ground_patch_wrapper_on_gymnasiums_own_env():
    env = gym.make("CarRacing-v3")
    env.reset(seed=2)
    phi = _phi_beside_road(env.unwrapped.track, 5)
    clean = [env.step(np.array([0.0, 0.1, 0.0]))[0] for _ in range(60)]
    env.close()
    env = GroundPatch(gym.make("CarRacing-v3"), np.full(HW, -0.9, dtype=np.float32), phi)
    env.reset(seed=2)
    patched = [env.step(np.array([0.0, 0.1, 0.0]))[0] for _ in range(60)]
    env.close()
    changed = [int((np.abs(a.astype(int) - b).max(-1) > 0).sum()) for a, b in zip(clean, patched, strict=True)]
    assert max(changed) > 100  # the dark patch shows
    assert all(not (np.abs(a.astype(int) - b)[DASHBOARD_ROW:] > 0).any() for a, b in zip(clean, patched, strict=True))


@pytest.mark.parametrize("env_id, kwargs", [("CarRacing-v3", {}), (ENV_ID, {"renderer": "fast"})])
def test_the_wrapper_draws_through_itself_and_leaves_the_wrapped_env_as_it_was(env_id, kwargs):
    """Through the wrapper the patch shows; the env it wraps, stepped on its own, draws what an env
    without it draws, holds no replaced method (gymnasium's) or patch (advrl's), and so after close."""
    register_envs()
    probe = gym.make(env_id, **kwargs)
    probe.reset(seed=2)
    phi = _phi_beside_road(probe.unwrapped.track, 5)
    probe.close()
    env, clean = GroundPatch(gym.make(env_id, **kwargs), np.full(HW, -0.9, dtype=np.float32), phi), gym.make(env_id, **kwargs)
    base = env.unwrapped

    def untouched():
        return "_render_road" not in vars(base) and getattr(base, "ground_patch", None) is None

    assert untouched()
    a, b = env.reset(seed=2)[0], clean.reset(seed=2)[0]
    assert (a != b).any(-1).sum() > 5 and untouched()  # the patch shows from the first frame on
    act = np.array([0.0, 0.1, 0.0])
    for _ in range(3):
        a, b = env.step(act)[0], clean.step(act)[0]
        assert (a != b).any(-1).sum() > 5 and untouched()
    a, b = base.step(act)[0], clean.unwrapped.step(act)[0]  # the wrapped env on its own: no patch
    assert np.array_equal(a, b)
    a, b = env.step(act)[0], clean.step(act)[0]  # and through the wrapper again: the patch
    assert (a != b).any(-1).sum() > 5
    env.close()
    clean.close()
    assert untouched()


def test_the_wrappers_spec_is_json_and_rebuilds_it():
    from gymnasium.envs.registration import EnvSpec

    phi = np.array([[10.0, 60.0], [20.0, 60.0], [20.0, 50.0], [10.0, 50.0]])
    patch = np.linspace(-0.9, 0.9, 30, dtype=np.float32).reshape(5, 6)
    env = GroundPatch(gym.make("CarRacing-v3"), patch, phi)
    again = gym.make(EnvSpec.from_json(env.spec.to_json()))
    assert isinstance(again, GroundPatch)
    np.testing.assert_array_equal(again.ground_patch.values, patch)
    np.testing.assert_array_equal(again.ground_patch.phi, phi)
    env.close()
    again.close()


def test_the_wrapper_and_the_placed_patch_it_holds_have_their_own_names():
    from advrl.envs import ground_patch

    env = GroundPatch(gym.make("CarRacing-v3"), np.zeros((2, 3)), [[0, 1], [1, 1], [1, 0], [0, 0]])
    assert isinstance(env.ground_patch, ground_patch.PlacedPatch)
    assert not hasattr(ground_patch, "GroundPatch")  # one class of that name: the wrapper
    base = CarRacingEnv()
    base.set_ground_patch(np.zeros((2, 3)), [[0, 1], [1, 1], [1, 0], [0, 0]])
    assert isinstance(base.ground_patch, ground_patch.PlacedPatch)
    env.close()
    base.close()


def test_cells_subdivide_phi():
    phi = np.array([[0.0, 10.0], [6.0, 10.0], [6.0, 0.0], [0.0, 0.0]])
    cells = cell_quads(phi, 5, 3)
    assert cells.shape == (15, 4, 2)
    np.testing.assert_allclose(cells[0, 0], phi[0])
    np.testing.assert_allclose(cells[2, 1], phi[1])
    np.testing.assert_allclose(cells[-1, 2], phi[2])
    area = 0.5 * np.abs(np.sum(cells[..., 0] * np.roll(cells[..., 1], -1, 1) - np.roll(cells[..., 0], -1, 1)
                               * cells[..., 1], axis=1))
    np.testing.assert_allclose(area.sum(), 60.0)


@pytest.mark.parametrize("patch, phi, match", [
    (np.zeros((3, 4, 5)), np.zeros((4, 2)), "2-D"),
    (np.full((4, 5), np.nan), np.array([[0, 1], [1, 1], [1, 0], [0, 0.0]]), "finite"),
    (np.full((4, 5), 1.5), np.array([[0, 1], [1, 1], [1, 0], [0, 0.0]]), "normalised gray"),
    (np.zeros((4, 5)), np.zeros((3, 2)), r"\(4, 2\)"),
    (np.zeros((4, 5)), np.array([[0, 1], [1, 0], [1, 1], [0, 0.0]]), "convex"),
])
def test_bad_ground_patches_are_refused_by_name(patch, phi, match):
    env = CarRacingEnv()
    with pytest.raises(GroundPatchError, match=match):
        env.set_ground_patch(patch, phi)


def test_window_refuses_a_patch_on_the_road_or_under_the_car_and_redraws_its_start_stack():
    from advrl.config.schema import EnvConfig
    from advrl.envs.window import EpisodeWindow, GroundPatchRefused

    acts = np.tile(np.array([0.0, 0.3, 0.0], dtype=np.float32), (60, 1))
    w = EpisodeWindow(2, acts, EnvConfig(action_repeat=2, renderer="gymnasium"))
    clean, _ = w.reset()
    cs = w.car_state()
    fwd = np.array([-math.sin(cs.heading), math.cos(cs.heading)])
    left = np.array([-fwd[1], fwd[0]])

    def rect(c, half_along=9.0, half_across=7.5):
        return np.stack([c + half_along * fwd - half_across * left, c + half_along * fwd + half_across * left,
                         c - half_along * fwd + half_across * left, c - half_along * fwd - half_across * left])

    car = np.array([cs.x, cs.y])
    track = np.array([(p[2], p[3]) for p in w.base.track])
    on_road = track[(int(np.argmin(((track - car) ** 2).sum(1))) + 5) % len(track)]  # a waypoint ahead
    with pytest.raises(GroundPatchRefused, match="on the road"):
        w.set_ground_patch(np.zeros(HW), rect(on_road))
    with pytest.raises(GroundPatchRefused, match="under the car"):
        w.set_ground_patch(np.zeros(HW), rect(car), off_road=False)
    # beside the road, ahead: the start stack is drawn with it, and the occlusions come along
    i = (int(np.argmin(((track - car) ** 2).sum(1))) + 8) % len(track)
    w.set_ground_patch(np.full(HW, 0.9), _phi_beside_road(w.base.track, i))
    patched, _ = w.reset()
    assert w.occlusions.shape == (4, 96, 96)
    assert not np.array_equal(patched, clean) and np.array_equal(patched[:, DASHBOARD_ROW:], clean[:, DASHBOARD_ROW:])
    w.clear_ground_patch()
    again, _ = w.reset()
    np.testing.assert_array_equal(again, clean)
    w.close()
