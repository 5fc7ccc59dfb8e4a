"""The unrolled model through the differentiable renderer (attack.mode=imagination,
attack.imagination=render): its config, its frames, its gradient, its benign unroll against the
simulator's, the problem the attack builds, and a tiny run from the command line.

The shipped policy and g drive a window of seed 2's track entered by the policy itself (60
decisions from reset, t = 2.4 s: past the zoom animation)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from advrl.attack.optimise import AttackProblem, LossProblem, imagination_loss
from advrl.attack.unrolled import (
    DIGITS_COLUMNS,
    PatchedView,
    UnrolledProblem,
    build_unrolled,
    unroll,
    unrolled_loss,
)
from advrl.config.schema import ConfigError, EnvConfig, ViewConfig
from advrl.envs.ground_map import MapCoverageError
from advrl.envs.window import EpisodeWindow
from advrl.eval.window_rollout import rollout_window
from advrl.geometry.camera import DASHBOARD_ROW
from tests.test_attack_cli import run_cli

T = 25
VIEW = ViewConfig(map="rasterised", texels_per_unit=4.0)


@pytest.fixture(scope="module")
def nets():
    import advrl

    cfg = advrl.compose()
    torch.set_num_threads(1)
    return advrl.load_policy(cfg), advrl.load_world_model(cfg)


@pytest.fixture(scope="module")
def lead(nets) -> np.ndarray:
    """(60, 3) the policy's own actions from reset on seed 2's track."""
    policy, _ = nets
    drive = EpisodeWindow(2, np.zeros((0, 3), np.float32), EnvConfig(action_repeat=2, renderer="fast"))
    stack, _ = drive.reset()
    actions = []
    for _ in range(60):
        with torch.no_grad():
            a = policy.act(torch.as_tensor(stack)[None])[0].numpy()
        actions.append(a)
        stack, *_ = drive.step(a)
    drive.close()
    return np.array(actions)


@pytest.fixture(scope="module")
def window(lead):
    w = EpisodeWindow(2, lead, EnvConfig(action_repeat=2, renderer="fast"))
    yield w
    w.close()


def phi_ahead(window, ahead=15.0, left=14.0) -> torch.Tensor:
    """(4, 2) a 10 x 8 rectangle `ahead` along the car's heading and `left` of it at the window start."""
    window.reset()
    cs = window.car_state()
    fwd = np.array([-np.sin(cs.heading), np.cos(cs.heading)])
    side = np.array([-fwd[1], fwd[0]])
    c = np.array([cs.x, cs.y]) + ahead * fwd + left * side
    return torch.tensor(np.array([c + 5 * fwd - 4 * side, c + 5 * fwd + 4 * side, c - 5 * fwd + 4 * side,
                                  c - 5 * fwd - 4 * side]), dtype=torch.float32)


def problem(nets, window, phi=None, objective="state", view=VIEW) -> UnrolledProblem:
    """The unrolled problem on `window`, its target path the simulator's benign path moved 3 units left."""
    policy, world = nets
    sim = rollout_window(window, policy, T)
    path = torch.tensor(sim.poses[:, :3], dtype=torch.float32)
    target = path.clone()
    target[:, 0] -= 3.0
    p = AttackProblem(policy=policy, world=world, window=window, phi=phi_ahead(window) if phi is None else phi,
                      target_frame=world.to_model(torch.zeros(1, 96, 96))[0], T=T, eps=0.9, action_repeat=2,
                      objective=objective, target_path=target, benign_path=path)
    return UnrolledProblem(p, build_unrolled(p, view))


@pytest.fixture(scope="module")
def rasterised(nets, window):
    return problem(nets, window)


# --- config ---------------------------------------------------------------------------------------
def test_the_unrolled_model_is_imaginations_default_and_its_keys_are_checked(typed_cfg):
    a = typed_cfg(["+experiment=straight", "attack.mode=imagination"]).attack
    assert a.imagination == "render" and a.view.map == "rasterised" and a.view.rollouts >= 1
    assert typed_cfg(["attack.imagination=vae", "attack.view.map=learned"]).attack.view.map == "learned"
    for override, match in (
            ("attack.imagination=world", r"^attack\.imagination='world' is not allowed: choose one of render, vae$"),
            ("attack.view.map=photo", r"^attack\.view\.map='photo' is not allowed: choose one of rasterised, learned$"),
            ("attack.view.texels_per_unit=0", r"^attack\.view\.texels_per_unit=0\.0 is out of range: allowed "
                                              r"0 < texels_per_unit <= 32$"),
            ("attack.view.rollouts=0", r"^attack\.view\.rollouts=0 is out of range: allowed 1\.\.256$")):
        with pytest.raises(ConfigError, match=match):
            typed_cfg(["+experiment=straight", "attack.mode=imagination", override])


def test_the_view_keys_leave_other_modes_digests_alone(typed_cfg):
    from advrl.io.digest import config_digest

    def digest(*over):
        return config_digest(typed_cfg(["+experiment=straight", *over]).as_dict())

    assert digest() == digest("attack.view.rollouts=3", "attack.imagination=vae")
    assert digest("attack.mode=imagination") != digest("attack.mode=imagination", "attack.view.rollouts=3")
    assert digest("attack.mode=imagination") != digest("attack.mode=imagination", "attack.imagination=vae")


# --- frames and gradient --------------------------------------------------------------------------
def test_its_frames_are_the_renderers(rasterised):
    """`PatchedView` (the map's ground plus the patch's change in a crop) draws what
    ViewRenderer.frames draws with the patch painted into the whole map."""
    view, renderer = rasterised.model.view, rasterised.model.renderer
    patch = torch.linspace(-0.9, 0.9, 25 * 30).reshape(1, 1, 25, 30)
    with torch.no_grad():
        states, _, _ = unroll(rasterised, patch)
        states = states[0, ::3]
        ours = view.frames(states, view.change(patch))
        theirs = renderer.frames(states, patch[0, 0], rasterised.phi, check=False)
        plain = renderer.frames(states, check=False)
    assert (theirs - plain).abs().amax((1, 2)).max() > 0.5, "the patch is in view"
    assert float((ours - theirs).abs().max()) < 1e-4
    assert float((view.frames(states, None) - plain).abs().max()) < 1e-5


def test_in_view_is_the_change_box_in_the_scene(rasterised):
    """`PatchedView.in_view` (NumPy, per frame) against the change's world box mapped into each
    state's scene by psi's inverse (`pixel_to_world_matrix`, torch), on poses around Phi: some
    see it, some do not."""
    from advrl.geometry.view import SCENE_SIZE, pixel_to_world_matrix

    view = rasterised.model.view
    change = view.change(torch.zeros(1, 1, 25, 30))
    corners = view.corners(change)
    centre = corners.mean(0)
    rng = np.random.default_rng(0)
    states = torch.zeros(200, 8, dtype=torch.float64)
    states[:, :2] = torch.from_numpy(centre + rng.uniform(-60.0, 60.0, size=(200, 2)))
    states[:, 2] = torch.from_numpy(rng.uniform(-np.pi, np.pi, 200))
    states[:, 7] = 2.0
    m = torch.linalg.inv(pixel_to_world_matrix(states[:, :3]))  # world -> state pixel
    uv = torch.einsum("bij,pj->bpi", m, torch.from_numpy(np.concatenate([corners, np.ones((4, 1))], 1)))[..., :2]
    lo, hi = uv.amin(1), uv.amax(1)
    rows, cols = SCENE_SIZE
    want = ((hi[:, 0] > 0) & (lo[:, 0] < cols) & (hi[:, 1] > 0) & (lo[:, 1] < rows)).tolist()
    got = [view.in_view(states[b:b + 1], corners) for b in range(len(states))]
    assert got == want and 20 <= sum(got) <= 180
    assert view.in_view(states, corners) == any(want)


def test_its_policy_calls_are_the_policys_act_with_its_gradient(nets, rasterised):
    """The unrolled model's actor (the network's plain-function form, no module overhead per call)
    gives `act`'s actions and input gradient bit for bit."""
    policy, _ = nets
    stack = (torch.rand(2, 4, 96, 96, generator=torch.Generator().manual_seed(6)) * 2 - 1)
    weights = torch.tensor([[1.0, -2.0, 0.5], [0.3, 0.7, -1.1]])
    outs = []
    for act in (rasterised.model.actor, policy.act):
        x = stack.clone().requires_grad_(True)
        a = act(x)
        outs.append((a.detach(), torch.autograd.grad((a * weights).sum(), x)[0]))
    assert torch.equal(outs[0][0], outs[1][0]) and torch.equal(outs[0][1], outs[1][1])
    assert not hasattr(rasterised.model.actor, "__self__")  # a plain function, not the module's bound act


def test_the_gradient_reaches_the_patch_through_the_renderer(nets, window, rasterised):
    patch = torch.zeros(1, 1, 25, 30).uniform_(-0.9, 0.9, generator=torch.Generator().manual_seed(0))
    patch.requires_grad_(True)
    loss, rec = rasterised.loss(patch, 0)
    assert torch.isfinite(loss) and rec.actions.shape == (T, 3)
    (grad,) = torch.autograd.grad(loss, patch)
    assert grad.abs().sum() > 0
    # Phi 200 units behind the car: never in view, so nothing reaches the patch
    behind = problem(nets, window, phi=phi_ahead(window, ahead=-200.0), view=ViewConfig(texels_per_unit=1.0))
    loss, _ = behind.loss(patch, 0)
    (grad,) = torch.autograd.grad(loss, patch)  # the optimiser can step on it
    assert torch.isfinite(loss) and float(grad.abs().sum()) == 0.0


@pytest.mark.parametrize("objective", ["frame", "untargeted"])
def test_the_other_objectives_on_the_unrolled_model(nets, window, objective):
    """Eq. 5's frame objective on the rendered frames after each decision (at the world model's
    resolution), and the untargeted objective (minus the state objective against the benign path)."""
    up = problem(nets, window, objective=objective)
    patch = torch.full((1, 1, 25, 30), 0.5, requires_grad=True)
    loss, _ = up.loss(patch, 0)
    (grad,) = torch.autograd.grad(loss, patch)
    assert torch.isfinite(loss) and grad.abs().sum() > 0
    if objective == "untargeted":
        states, _, _ = unroll(up, patch.detach())
        assert float(loss.detach()) == pytest.approx(-float(((states[0, 1:, :2] - up.benign_path[1:, :2]) ** 2).sum(-1).mean()))


@pytest.mark.parametrize("source", ["rasterised", "learned"])
def test_the_benign_unroll_follows_the_simulators_benign_rollout(nets, window, source):
    """No patch: the unrolled model's poses (the policy on rendered frames, g) stay within a world
    unit of the simulator's over T = 25 decisions (measured on seed 2, 5 and 11: at most 0.43
    units, growing steadily with t; the bound leaves twice that)."""
    policy, _ = nets
    up = problem(nets, window, view=ViewConfig(map=source, texels_per_unit=4.0, rollouts=4))
    with torch.no_grad():
        states, actions, _ = unroll(up, None)
        loss, _ = unrolled_loss(up, None)
    sim = rollout_window(window, policy, T)
    gap = np.linalg.norm(states[0, :, :2].numpy() - sim.poses[:, :2], axis=1)
    assert gap[0] == pytest.approx(0.0, abs=1e-4) and gap.max() < 1.0, gap.round(2)
    assert np.abs(actions[0].numpy() - sim.actions).mean() < 0.1
    assert np.isfinite(float(loss))


def test_with_view_score_the_digits_follow_the_simulators_score(nets, window):
    """attack.view.score=true: the benign unroll's reward digits (the dashboard's left end) are the
    simulator's along its benign rollout, where the start's held digits are not once its score
    moves; the poses are the same as with the digits held (g and the policy see no difference
    before the digits change)."""
    policy, _ = nets
    held = problem(nets, window)
    follow = problem(nets, window, view=ViewConfig(map="rasterised", texels_per_unit=4.0, score=True))
    assert held.model.score is None and follow.model.score is not None
    with torch.no_grad():
        _, _, frames_held = unroll(held, None)
        _, _, frames = unroll(follow, None)
    sim = rollout_window(window, policy, T)
    world = torch.as_tensor(sim.frames[1:T], dtype=torch.float32)[:, DASHBOARD_ROW:, :DIGITS_COLUMNS]
    ours = torch.stack(frames)[:, 0, DASHBOARD_ROW:, :DIGITS_COLUMNS]
    theirs = torch.stack(frames_held)[:, 0, DASHBOARD_ROW:, :DIGITS_COLUMNS]
    moved = (world - world[:1]).abs().amax((1, 2)) > 0.1
    assert moved.sum() >= 5, "the simulator's score shows another number within the window"
    err, err_held = ((ours - world).abs() * 128).mean((1, 2)), ((theirs - world).abs() * 128).mean((1, 2))
    # the same number shown at most frames (a tile's contact may come a decision apart), and far
    # closer than the held digits over the frames where the world's number moved
    assert float((err < 0.5).float().mean()) >= 0.8 and float(err.mean()) < 2.0, err
    assert float(err_held[moved].mean()) > 5.0 * float(err[moved].mean()), (err, err_held)


def test_a_learned_map_names_the_uncovered_area_and_the_rollouts_to_raise(nets, window):
    """A view beyond what the recorded drives saw, and a patch whose surroundings they never saw:
    each one line naming the area and attack.view.rollouts."""
    up = problem(nets, window, view=ViewConfig(map="learned", texels_per_unit=4.0, rollouts=4))
    far = up.model.starts[0, -1:].clone()
    far[:, 0] += 40.0  # a car 40 units to one side: ground no recorded drive saw
    with pytest.raises(MapCoverageError, match=r"^attack\.view\.map=learned: the ground map does not cover world x in "
                                               r"\[.*, y in \[.*: raise attack\.view\.rollouts") as e:
        up.model.check(far)
    assert "\n" not in str(e.value) and isinstance(e.value, ConfigError)  # the command line's one line
    # a Phi 40 units behind the window's start: inside the map's box, but no drive saw the ground around it
    with pytest.raises(MapCoverageError, match=r"^attack\.view\.map=learned: the ground map does not cover world x in "
                                               r"\[.*\] around the patch at Phi .*: raise attack\.view\.rollouts") as e:
        up.model.patch_change(torch.zeros(25, 30), phi_ahead(window, ahead=-40.0, left=0.0))
    assert "\n" not in str(e.value) and isinstance(e.value, ConfigError)
    assert up.model.patch_change(torch.zeros(25, 30), up.phi) is not None  # the window's own Phi: seen


def test_a_window_that_starts_in_the_zoom_animation_is_one_line(nets):
    early = EpisodeWindow(2, np.tile(np.array([[0.0, 0.5, 0.0]], np.float32), (10, 1)), EnvConfig(action_repeat=2))
    try:
        with pytest.raises(ConfigError, match=r"^attack\.mode=imagination: the window's start stack: state 0 has "
                                              r"t=0\.\d+ s: in gymnasium's zoom animation") as e:
            problem(nets, early)
        assert "\n" not in str(e.value)
    finally:
        early.close()


# --- the attack's problem -------------------------------------------------------------------------
def test_imagination_builds_the_unrolled_model_once_and_vae_keeps_the_world_models(nets, window, typed_cfg):
    from advrl.attack.patch_attack import PhysicalPatchAttack

    base = problem(nets, window).base

    def attack(*over):
        cfg = typed_cfg(["+experiment=straight", "attack.mode=imagination", "attack.view.texels_per_unit=2", *over])
        setup = SimpleNamespace(cfg=cfg, problem=lambda w: base)
        return SimpleNamespace(setup=setup, cfg=cfg, window=window)

    vae = PhysicalPatchAttack.problem(attack("attack.imagination=vae"))
    assert isinstance(vae, LossProblem) and vae.loss_fn is imagination_loss
    a = attack()
    a.starts = []
    first, second = PhysicalPatchAttack.problem(a), PhysicalPatchAttack.problem(a)
    assert isinstance(first, UnrolledProblem) and first.model is second.model
    assert first.model.renderer.ground.texels_per_unit == 2.0
    assert isinstance(first.model.view, PatchedView)


# --- attack.eot: the conditions as rows of one batch ------------------------------------------------
@pytest.fixture(scope="module")
def pool(nets, window, lead):
    """Three built starts of the window: the nominal one and ones entered 1 and 2 decisions
    earlier, each with its own target (its benign path moved 3 units left)."""
    import advrl.attack.eot as E
    from advrl.envs.conditions import StartVariant

    policy, _ = nets
    out = []
    for shift in (0, -1, -2):
        w = window if shift == 0 else EpisodeWindow(2, lead[:len(lead) + shift], EnvConfig(action_repeat=2, renderer="fast"))
        path = rollout_window(w, policy, T).poses[:, :3].copy()
        path[:, 0] -= 3.0
        out.append(E.BuiltStart(StartVariant(shift, None), w, path, path[-1], path[-1]))
    yield out
    for s in out[1:]:
        s.close()


def eot_problem(nets, window, pool, samples, **ranges):
    from advrl.attack.unrolled import UnrolledEotProblem
    from advrl.config.schema import EotConfig
    from advrl.envs.conditions import ConditionSampler

    base = problem(nets, window).base
    paths = [s.trajectory for s in pool]
    model = build_unrolled(base, VIEW, paths=paths)
    eot = EotConfig(samples=samples, starts=len(pool), start_shift=1, **ranges)
    return UnrolledEotProblem(base, model, pool, ConditionSampler(eot), samples, 0, base.phi.double().numpy())


def test_one_condition_through_the_rows_is_the_nominal_unroll(nets, window, pool):
    """The nominal condition as a row of its own (the start's stack, its digits and target read
    as attack.eot's rows read them) gives the nominal unrolled loss and gradient exactly; drawn
    with no placement or appearance range, attack.eot's K = 1 gives them to float rounding (Phi
    moved by zero is Phi to rounding)."""
    from advrl.attack.unrolled import UnrolledRows
    from advrl.envs.conditions import NOMINAL

    up = eot_problem(nets, window, pool[:1], 1, along=0.0, across=0.0, rotation=0.0, gain=0.0, offset=0.0)
    nominal = UnrolledProblem(up.base, up.model)
    patch = (torch.rand(1, 1, 25, 30, generator=torch.Generator().manual_seed(4)) * 1.8 - 0.9).requires_grad_(True)
    want, _ = nominal.loss(patch, 0)
    (want_grad,) = torch.autograd.grad(want, patch)
    states, digits, target, score = up._start(pool[0])
    assert score is None  # attack.view.score off: the digits held
    rows = UnrolledRows(states[None], [up.phi0], [NOMINAL], [target], digits[None])
    got, _ = unrolled_loss(up, patch, rows)
    (got_grad,) = torch.autograd.grad(got, patch)
    assert torch.equal(got.detach(), want.detach()) and torch.equal(got_grad, want_grad) and want_grad.abs().sum() > 0
    drawn, _ = up.loss(patch, 0)
    (drawn_grad,) = torch.autograd.grad(drawn, patch)
    assert float(drawn.detach()) == pytest.approx(float(want.detach()), rel=1e-5)
    torch.testing.assert_close(drawn_grad, want_grad, rtol=1e-3, atol=1e-4 * float(want_grad.abs().max()))


def test_k_conditions_in_one_batch_are_the_mean_of_k_unrolls(nets, window, pool):
    """attack.eot's K = 3 conditions (each its own start, Phi, appearance and target) as rows of
    one batch: the loss and gradient of the mean of the 3 unrolls, each alone, to float rounding;
    the conditions differ (their starts and losses do)."""
    from advrl.attack.unrolled import UnrolledRows

    up = eot_problem(nets, window, pool, 3)
    patch = (torch.rand(1, 1, 25, 30, generator=torch.Generator().manual_seed(5)) * 1.8 - 0.9).requires_grad_(True)
    rows = up.rows(7)
    assert len(rows) == 3 and len({round(float(c.gain), 6) for c in rows.conditions}) == 3
    loss, rec = up.loss(patch, 7)
    (grad,) = torch.autograd.grad(loss, patch)
    singles = []
    for b in range(3):
        one = UnrolledRows(rows.starts[b:b + 1], rows.phis[b:b + 1], rows.conditions[b:b + 1], rows.targets[b:b + 1],
                           rows.digits[b:b + 1])
        singles.append(unrolled_loss(up, patch, one)[0])
    grads = [torch.autograd.grad(x, patch)[0] for x in singles]
    assert float(loss.detach()) == pytest.approx(float(torch.stack(singles).mean().detach()), rel=1e-5)
    assert len({float(x.detach()) for x in singles}) == 3 and len({float(x[0, -1, 7]) for x in rows.starts.split(1)}) == 3
    # a batch of 3 and a batch of 1 sum in other orders, amplified through the T decisions; by how
    # much depends on the CPU's kernels, so the floor is a share of the largest element: a row mixed
    # up with another or left out moves the mean by far more
    torch.testing.assert_close(grad, torch.stack(grads).mean(0), rtol=1e-3, atol=1e-3 * float(grad.abs().max()))
    assert rec.actions.shape == (T, 3)


def test_eot_with_imagination_is_the_unrolled_models_and_vae_is_refused(typed_cfg, nets, window, pool):
    from advrl.attack.patch_attack import PhysicalPatchAttack
    from advrl.attack.unrolled import UnrolledEotProblem

    cfg = typed_cfg(["+experiment=straight", "attack.mode=imagination", "attack.eot.samples=2", "attack.eot.starts=3",
                     "attack.view.texels_per_unit=2"])
    assert cfg.attack.eot.on and cfg.attack.imagination == "render"
    with pytest.raises(ConfigError, match=r"^attack\.imagination='vae' with attack\.eot\.samples=2: the unrolled model "
                                          r"over conditions is the differentiable renderer's: allowed "
                                          r"attack\.imagination='render'$"):
        typed_cfg(["+experiment=straight", "attack.mode=imagination", "attack.eot.samples=2", "attack.imagination=vae"])
    base = problem(nets, window).base
    setup = SimpleNamespace(cfg=cfg, problem=lambda w: base, scenario=SimpleNamespace(phi=base.phi.double().numpy()))
    a = SimpleNamespace(setup=setup, cfg=cfg, window=window, starts=pool)
    first, second = PhysicalPatchAttack.problem(a), PhysicalPatchAttack.problem(a)
    assert isinstance(first, UnrolledEotProblem) and first.model is second.model and first.samples == 2
    x0, y0, x1, y1 = first.model.renderer.ground.region
    ends = np.array([s.trajectory[-1, :2] for s in pool])
    assert (ends[:, 0] > x0).all() and (ends[:, 0] < x1).all() and (ends[:, 1] > y0).all() and (ends[:, 1] < y1).all()


# --- attack.select=model: the patch chosen on validation rows of the unrolled model -----------------
def test_the_model_judge_is_the_state_objective_of_the_validation_rows_with_no_simulator(nets, window, pool,
                                                                                        monkeypatch):
    """attack.select=model's judge over the validation conditions (nominal first): the mean state
    objective of one no-gradient batch of their unrolls, each against its own start's target, the
    share whose unrolled car ends within the radius and the largest distance; it steps no
    simulator (EpisodeWindow.step refused while it judges)."""
    from advrl.attack.unrolled import model_judge
    from advrl.envs.conditions import NOMINAL
    from advrl.eval.objective import state_loss

    up = eot_problem(nets, window, pool, 2)
    drawn = up.rows(3).conditions
    conditions = [(NOMINAL, pool[0]), (drawn[0], pool[1]), (drawn[1], pool[2])]
    patch = torch.rand(1, 1, 25, 30, generator=torch.Generator().manual_seed(6)) * 1.8 - 0.9
    rows = up.condition_rows((start, cond) for cond, start in conditions)
    states, _, _ = unroll(up, patch, rows)
    losses = [float(state_loss(states[b, 1:, :2], rows.targets[b])) for b in range(3)]
    dists = [float(np.hypot(*(states[b, -1, :2].double().numpy() - s.pose[:2]))) for b, (_, s) in enumerate(conditions)]
    radius = sorted(dists)[1]  # two of the three rows within it
    monkeypatch.setattr(EpisodeWindow, "step", lambda *a, **k: pytest.fail("the model judge stepped a simulator"))
    judge = model_judge(lambda: up, conditions, None, radius)
    loss, share, worst = judge(patch.clone().requires_grad_(True))
    assert loss == pytest.approx(np.mean(losses), rel=1e-6) and share == pytest.approx(2 / 3)
    assert worst == pytest.approx(max(dists), rel=1e-6) and len(set(losses)) == 3
    assert judge(patch) == (loss, share, worst)  # the rows read once, the same numbers again


def test_the_model_judge_without_eot_is_the_nominal_unrolls_loss_and_success(nets, window, rasterised):
    from advrl.attack.unrolled import model_judge

    patch = torch.rand(1, 1, 25, 30, generator=torch.Generator().manual_seed(7)) * 1.8 - 0.9
    want = float(unrolled_loss(rasterised, patch)[0])
    states, _, _ = unroll(rasterised, patch)
    end = states[0, -1, :2].double().numpy()
    near, far = np.r_[end + 0.5, 0.0], np.r_[end + 5.0, 0.0]
    judged, hit, d = model_judge(lambda: rasterised, [], near, 1.0)(patch)
    assert judged == pytest.approx(want, rel=1e-6) and hit is True and d == pytest.approx(np.hypot(0.5, 0.5), rel=1e-5)
    assert model_judge(lambda: rasterised, [], far, 1.0)(patch)[1:] == (False, pytest.approx(np.hypot(5.0, 5.0), rel=1e-5))


def test_select_model_is_imaginations_through_the_renderer_on_the_state_objective(typed_cfg):
    from advrl.attack.optimise import Selection
    from advrl.attack.setup import AttackSetup

    cfg = typed_cfg(["+experiment=straight", "attack.mode=imagination", "attack.select=model", "attack.select_every=5"])
    plan = AttackSetup.plan(SimpleNamespace(cfg=cfg, initial_patch=lambda r=0: None), judge=lambda p: (0.0, True))
    assert isinstance(plan.selection, Selection) and plan.selection.every == 5
    for over in (["attack.mode=closed_loop"], ["attack.mode=imagination", "attack.imagination=vae"],
                 ["attack.mode=imagination", "attack.objective=frame"]):
        with pytest.raises(ConfigError, match=r"^attack\.select=model with attack\.mode=\w+, .*: allowed only with "
                                              r"attack\.mode=imagination, attack\.imagination=render and "
                                              r"attack\.objective=state \(.*\)$"):
            typed_cfg(["+experiment=straight", "attack.select=model", *over])


@pytest.mark.slow  # the unrolled problem is built through patch_attack in the default run; the CLI smoke in the full run
@pytest.mark.parametrize("eot", [[], ["attack.eot.samples=2", "attack.eot.starts=2"],
                                 ["attack.select=model", "attack.select_every=1", "attack.eot.samples=2",
                                  "attack.eot.starts=2", "attack.eot.validation=2", "attack.eot.validate_every=1"]])
def test_a_tiny_imagination_attack_runs_from_the_command_line(tmp_path, eot):
    run = tmp_path / "run"
    p = run_cli(["+experiment=straight", "attack.mode=imagination", "attack.T=10", "attack.iterations=3",
                 "attack.view.texels_per_unit=2", "eval.random_patches=1", "eval.robust.conditions=0",
                 "eval.margin=false", *eot, f"scenario.cache_dir={tmp_path / 'cache'}", f"hydra.run.dir={run}"])
    assert p.returncode == 0, p.stderr[-3000:]
    m = json.loads((run / "metrics.json").read_text())
    assert m["mode"] == "imagination" and m["iterations"] == 3 and np.isfinite(m["runs"]["attack"]["target_distance"])
    config = (run / "config.yaml").read_text()
    assert "imagination: render" in config and "texels_per_unit: 2.0" in config
    assert f"samples: {2 if eot else 1}" in config
    if "attack.select=model" in eot:  # each iteration's patch judged on the two validation rows of the model
        assert m["selection"]["by"] == "model" and m["selection"]["checks"] == 3 and m["selection"]["validation"] == 2
        assert 0.0 <= m["selection"]["judged_success"] <= 1.0
        assert "the best of 3 judged in the unrolled model (no simulator)" in p.stdout + p.stderr
