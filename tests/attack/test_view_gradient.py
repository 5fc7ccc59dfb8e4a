"""attack.view_gradient, the exact closed-loop gradient: pass 2's frames carry how the whole view
moves with g's car states (the differentiable renderer's derivative), their values the simulator's.

Its config and refusals; the motion term against a finite difference of the renderer; the closed
loop's loss and actions unchanged bit for bit with the gradient changed (K = 1, both gradients'
composites, both objectives); the batched pass over K conditions the mean of K single passes; a
tiny run from the command line. Off, the closed loop is today's bit for bit:
tests/attack/test_speed.py (against benchmarks/base_attack.py). The renderer's own gradients:
tests/envs/test_view_renderer.py (test_gradients_reach_the_patch_and_every_state_field,
test_gradcheck_dashboard)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

import advrl.attack.eot as E
from advrl.attack.closed_loop import _patch_frames, closed_loop_loss, simulate_conditions
from advrl.attack.optimise import AttackProblem, init_patch
from advrl.attack.view_gradient import ViewGradient
from advrl.config.schema import ConfigError, ViewConfig
from advrl.envs.ground_map import GroundMap
from advrl.envs.view_renderer import ViewRenderer
from advrl.eval.objective import state_loss
from tests.attack.test_eot import _builtins
from tests.attack.test_optimise import make_problem, problem_parts  # noqa: F401  (the fixture)
from tests.test_attack_cli import run_cli

VIEW = ViewConfig(map="rasterised", texels_per_unit=4.0)  # the unrolled model's default map


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: every op deterministic, so two passes' equal values are equal bits."""
    from advrl.utils.device import torch_threads

    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def view(problem_parts):  # noqa: F811
    return ViewGradient.build(make_problem(problem_parts, T=6, objective="state"), VIEW)


def _states(parts, n=4):
    """(n, 8) float64: the car states of the synthetic window's first n decisions (gas, no steering)."""
    window = parts[2]
    window.reset()
    out = []
    for _ in range(n):
        window.step(np.array([0.1, 0.5, 0.0], np.float32))
        out.append(window.car_state().as_array())
    window.reset()
    return torch.tensor(np.array(out), dtype=torch.float64)


# --- config ---------------------------------------------------------------------------------------
def test_the_option_is_off_by_default_and_refused_where_it_has_no_meaning(typed_cfg):
    assert typed_cfg(["+experiment=straight"]).attack.view_gradient is False
    on = typed_cfg(["+experiment=straight", "attack.view_gradient=true"]).attack
    assert on.view_gradient is True
    assert typed_cfg(["+experiment=straight", "attack.view_gradient=true", "attack.eot.samples=4"]).attack.eot.on
    assert typed_cfg(["+experiment=straight", "attack.view_gradient=true", "attack.mode=ensemble",
                      "attack.ensemble=[closed_loop,search]"]).attack.member("closed_loop").view_gradient
    for over, match in (
            (["attack.mode=search"], r"^attack\.view_gradient=true with attack\.mode=search: allowed only with "
                                     r"attack\.mode=closed_loop, or attack\.mode=ensemble with closed_loop in "
                                     r"attack\.ensemble \(it is the closed loop's backward pass\)$"),
            (["attack.mode=imagination"], r"^attack\.view_gradient=true with attack\.mode=imagination: allowed only"),
            (["attack.mode=digital"], r"^attack\.view_gradient=true with attack\.mode=digital: allowed only"),
            (["attack.mode=ensemble", "attack.ensemble=[search,imagination]"],
             r"^attack\.view_gradient=true with attack\.mode=ensemble: allowed only"),
            (["attack.pose_gradient=false"], r"^attack\.view_gradient=true with attack\.pose_gradient=false: allowed "
                                             r"only with attack\.pose_gradient=true \(the car states' gradient comes "
                                             r"through g's chain\)$")):
        with pytest.raises(ConfigError, match=match):
            typed_cfg(["+experiment=straight", "attack.view_gradient=true", *over])


def test_off_leaves_the_digest_alone_and_on_changes_it(typed_cfg):
    from advrl.io.digest import config_digest

    def digest(*over):
        cfg = typed_cfg(["+experiment=straight", *over]).as_dict()
        return config_digest(cfg), cfg

    off, cfg = digest()
    assert cfg["attack"]["view_gradient"] is False
    assert off == config_digest({**cfg, "attack": {k: v for k, v in cfg["attack"].items() if k != "view_gradient"}})
    assert digest("attack.view_gradient=true")[0] != off


def test_the_problem_refuses_it_without_the_pose_gradient(problem_parts, view):  # noqa: F811
    with pytest.raises(ValueError, match=r"^view_gradient with pose_gradient=False: allowed only with "
                                         r"pose_gradient=True"):
        dataclasses.replace(make_problem(problem_parts), pose_gradient=False, view_gradient=view)
    p = make_problem(problem_parts, T=3, objective="state")
    p.view_gradient, p.pose_gradient = view, False
    with pytest.raises(ValueError, match=r"^view_gradient with pose_gradient=False"):
        p.loss(torch.zeros(1, 1, 25, 30, requires_grad=True), 0)


def test_it_draws_on_attack_views_map_as_the_unrolled_model_reads_it(problem_parts, typed_cfg, monkeypatch):  # noqa: F811
    """R is built on attack.view's map (its source, resolution, and the run's seed for a learned
    map's drives): `ViewGradient.build` reads the view it is given, and the attack's problem gives
    it attack.view."""
    from types import SimpleNamespace

    from advrl.attack.setup import AttackSetup

    p = make_problem(problem_parts, T=6, objective="state")
    coarse = ViewGradient.build(p, ViewConfig(map="rasterised", texels_per_unit=2.0)).renderer.ground
    assert coarse.texels_per_unit == 2.0 and coarse.full
    seen = []
    monkeypatch.setattr(ViewGradient, "build", classmethod(lambda cls, q, view, seed=0: seen.append((view, seed)) or cls(None)))
    cfg = typed_cfg(["+experiment=straight", "attack.view_gradient=true", "attack.view.map=learned",
                     "attack.view.texels_per_unit=2", "attack.view.rollouts=3", "seed=5"])
    setup = SimpleNamespace(cfg=cfg, policy=p.policy, world=p.world, phi=p.phi, target_frame=p.target_frame,
                            scenario=SimpleNamespace(T=6), target_path=p.target_path, benign_path=None)
    q = AttackSetup.problem(setup, p.window)
    assert isinstance(q.view_gradient, ViewGradient)
    assert seen == [(ViewConfig(map="learned", texels_per_unit=2.0, rollouts=3), 5)]


# --- the motion term ------------------------------------------------------------------------------
def test_the_motion_is_zero_in_value_and_the_renderers_derivative_in_the_state(problem_parts, view):  # noqa: F811
    """Its vector-Jacobian product in each state field is the renderer's central difference (the
    renderer in float64 on the same map, so the difference is not rounding)."""
    g = view.renderer.ground
    r64 = ViewRenderer(GroundMap(g.texture.double(), g.coverage, g.origin, g.texels_per_unit),
                       digits=view.renderer.digits)
    ours = ViewGradient(r64)
    states = _states(problem_parts)
    weight = torch.rand(len(states), 96, 96, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    x = states.clone().requires_grad_(True)
    moved = ours.motion(x, torch.float64)
    assert torch.equal(moved, torch.zeros_like(moved))
    (grad,) = torch.autograd.grad((moved * weight).sum(), x)
    h = 1e-7  # small: few pixels' samples cross a texel's edge, where bilinear sampling's slope jumps
    for field, name in enumerate(("x", "y", "heading", "vx", "vy", "yaw_rate", "steer")):
        step = torch.zeros_like(states)
        step[:, field] = h
        with torch.no_grad():
            diff = ((r64.frames(states + step) - r64.frames(states - step)) * weight).sum((1, 2)) / (2 * h)
        assert torch.allclose(grad[:, field], diff, rtol=2e-3, atol=1e-3), (name, grad[:, field], diff)
        if name in ("x", "y", "heading", "steer"):  # the ground and the front wheels move
            assert float(grad[:, field].abs().min()) > 1.0, name
    assert float(grad[:, 3:5].abs().sum(1).min()) > 0.05, "the speed and ABS bars move with the velocity"


def test_states_the_renderer_does_not_draw_add_no_motion(problem_parts, view):  # noqa: F811
    states = _states(problem_parts, 3).float()
    states[1, 0] += 1000.0  # the view beyond the map
    states[2, 7] = 0.5      # in the zoom animation
    assert view.drawn(states).tolist() == [True, False, False]
    x = states.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad((view.motion(x) * torch.rand(3, 96, 96)).sum(), x)
    assert grad[0].abs().sum() > 0 and float(grad[1:].abs().sum()) == 0.0


# --- the closed loop ------------------------------------------------------------------------------
@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("objective", ["state", "frame"])
def test_the_loss_stays_the_simulators_and_the_gradient_gains_the_views_motion(problem_parts, view, objective,  # noqa: F811
                                                                                exact):
    p = make_problem(problem_parts, T=6, objective=objective)
    p.exact_gradient = exact
    patch = init_patch((25, 30), p.eps, 1.0, seed=11, device="cpu").requires_grad_(True)
    loss_off, rec_off = p.loss(patch, 0)
    (g_off,) = torch.autograd.grad(loss_off, patch)
    p.view_gradient = view
    loss_on, rec_on = p.loss(patch, 0)
    (g_on,) = torch.autograd.grad(loss_on, patch)
    assert torch.equal(loss_on, loss_off) and np.array_equal(rec_on.actions, rec_off.actions)
    assert bool(torch.isfinite(g_on).all())
    change = float((g_on - g_off).norm() / g_off.norm())
    assert change > 1e-4, change  # the view's motion reaches the patch through the policy and g


def _reference_loss(p, patch, view):
    """The closed loop's state objective with the view's motion, decision by decision: g stepped by
    autograd (``true + g(s, a) - g(s, a).detach()``), each frame the simulator's plus
    ``R(s) - R(s).detach()`` with the patch's surrogate pasted at s's pose, a_t = pi(stack_t)."""
    run = p.conditions(0, (25, 30))[0]
    s = simulate_conditions(p, patch, [run])[0]
    k, T = s["frames"].shape[0] - p.T, p.T
    _, origins, in_view = run.plain(s["poses"].numpy(), s["times"].numpy())

    def paste(j, frame, pose):
        surrogate = _patch_frames(run.plain, run.phi, frame, patch, pose, s["times"][j:j + 1],
                                  s["occlusions"][j:j + 1], placed=(origins[j:j + 1], in_view[j:j + 1]))
        return s["patched"][j:j + 1] + (surrogate - surrogate.detach())

    frames = [paste(j, s["frames"][j:j + 1], s["poses"][j:j + 1])[0] for j in range(k)]
    car, xy = s["states"][:1], []
    for t in range(T):
        a = p.policy.act(torch.stack(frames[t:t + k])[None])
        step = p.world.dynamics.step(car, a)
        car = s["states"][t + 1:t + 2] + (step - step.detach())
        xy.append(car[0, :2])
        if t < T - 1:
            j = t + k
            view_t = view.renderer.frames(car, check=False)
            frames.append(paste(j, s["frames"][j:j + 1] + (view_t - view_t.detach()), car[:, :3])[0])
    return state_loss(torch.stack(xy), p.target_path)


@pytest.fixture(scope="module")
def shipped_nets():
    import advrl

    cfg = advrl.compose()
    return advrl.load_policy(cfg), advrl.load_world_model(cfg)


def test_the_gradient_is_the_decision_by_decision_loops(problem_parts, view, shipped_nets):  # noqa: F811
    """Every hop: a_t moves the states after it through g, their frames (the view and the
    patch's place), the later actions, and so on, as a loop decision by decision has it (the
    shipped agent, which reads the road: its gradient is far from today's)."""
    policy, world = shipped_nets
    p = make_problem((policy, world, *problem_parts[2:4], world.to_model(torch.zeros(1, 96, 96))[0]), T=8,
                     objective="state")
    patch = init_patch((25, 30), p.eps, 1.0, seed=5, device="cpu").requires_grad_(True)
    (want,) = torch.autograd.grad(_reference_loss(p, patch, view), patch)
    (off,) = torch.autograd.grad(p.loss(patch, 0)[0], patch)
    p.view_gradient = view
    (got,) = torch.autograd.grad(p.loss(patch, 0)[0], patch)
    assert torch.allclose(got, want, rtol=1e-3, atol=1e-4 * float(want.abs().max()))
    assert float((want - off).norm()) > 0.1 * float(want.norm()), float((want - off).norm() / want.norm())


def test_the_batched_pass_over_conditions_is_the_mean_of_single_passes(problem_parts, view):  # noqa: F811
    T = 4
    base, conds = _builtins(problem_parts, T)
    base.view_gradient = view
    phi0 = base.phi.double().numpy()
    try:
        patch = (torch.rand(1, 1, 25, 30, generator=torch.Generator().manual_seed(3)) - 0.5).requires_grad_(True)
        runs = [E.condition_run(c, s, phi0, (25, 30), "cpu") for c, s in conds]
        loss, _ = closed_loop_loss(base, patch, runs)
        (grad,) = torch.autograd.grad(loss, patch)
        base.view_gradient = None
        (off,) = torch.autograd.grad(closed_loop_loss(base, patch, runs)[0], patch)
        singles, grads = [], []
        for c, s in conds:
            x = patch.detach().clone().requires_grad_(True)
            p = AttackProblem(policy=base.policy, world=base.world, window=s.window,
                              phi=torch.as_tensor(c.phi(phi0), dtype=torch.float32), target_frame=base.target_frame,
                              T=T, eps=base.eps, action_repeat=2, objective="state",
                              target_path=torch.as_tensor(s.trajectory, dtype=torch.float32), view_gradient=view)
            single, _ = p.loss(c.appear(x), 0)
            singles.append(single)
            grads.append(torch.autograd.grad(single, x)[0])
        assert float(loss.detach()) == pytest.approx(float(torch.stack(singles).detach().mean()), rel=1e-4)
        want = torch.stack(grads).mean(0)
        assert torch.allclose(grad, want, rtol=1e-3, atol=1e-4 * float(want.abs().max()))
        assert float((grad - off).norm()) > 1e-4 * float(off.norm()), "on, the K runs' gradient is another"
    finally:
        for _, s in conds:
            s.close()


@pytest.mark.slow  # the option is tested in process above; the CLI wiring in the full run
def test_a_tiny_attack_with_the_view_gradient_runs_from_the_command_line(tmp_path):
    run = tmp_path / "run"
    p = run_cli(["+experiment=straight", "attack.view_gradient=true", "attack.T=10", "attack.iterations=2",
                 "attack.select_every=1", "eval.random_patches=1", "eval.robust.conditions=0", "eval.margin=false",
                 f"scenario.cache_dir={tmp_path / 'cache'}", f"hydra.run.dir={run}"])
    assert p.returncode == 0, p.stderr[-3000:]
    m = json.loads((run / "metrics.json").read_text())
    assert m["mode"] == "closed_loop" and m["iterations"] == 2 and np.isfinite(m["runs"]["attack"]["target_distance"])
    assert "view_gradient: true" in (run / "config.yaml").read_text()
