"""Both attack modes on tiny settings: the gradient reaches the patch, the box holds, resume works."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from advrl.attack.closed_loop import g_chain, g_transfer, simulate_conditions
from advrl.attack.optimise import (
    AttackProblem,
    AttackState,
    LossProblem,
    imagination_loss,
    init_patch,
    optimise_patch,
)
from advrl.config.schema import EnvConfig
from advrl.envs.window import EpisodeWindow
from advrl.policy.networks import BetaActorCritic
from advrl.world_model.dynamics import CarDynamics
from advrl.world_model.mdrnn import MDRNN
from advrl.world_model.predictor import WorldModel
from advrl.world_model.vae import VAE


def tiny_nets():
    """(policy, world model): small, seeded, frozen networks for the attack's tests."""
    torch.manual_seed(0)
    policy = BetaActorCritic().eval()
    world = WorldModel(VAE(latent=8, resolution=32, channels=(4, 8, 8, 8)), MDRNN(latent=8, hidden=16, gaussians=2),
                       CarDynamics(hidden=16, action_repeat=2)).eval()
    torch.nn.init.normal_(world.dynamics.net[-1].weight, std=0.5)  # g starts action-blind (zero last layer)
    for prm in [*policy.parameters(), *world.parameters()]:
        prm.requires_grad_(False)
    return policy, world


@pytest.fixture(scope="module")
def problem_parts():
    policy, world = tiny_nets()
    start = np.tile(np.array([[0.0, 0.6, 0.0]], np.float32), (30, 1))
    window = EpisodeWindow(2, start, EnvConfig(action_repeat=2, renderer="fast"))
    stack, poses = window.reset()
    cs = window.car_state()
    # Phi: a rectangle just ahead-left of the car, in view at the start
    fwd = np.array([-np.sin(cs.heading), np.cos(cs.heading)])
    left = np.array([-fwd[1], fwd[0]])
    c = np.array([cs.x, cs.y]) + 15 * fwd + 10 * left
    phi = np.array([c + 5 * fwd - 4 * left, c + 5 * fwd + 4 * left, c - 5 * fwd + 4 * left, c - 5 * fwd - 4 * left])
    target = world.to_model(torch.zeros(1, 96, 96))[0]
    yield policy, world, window, torch.tensor(phi, dtype=torch.float32), target
    window.close()


def make_problem(parts, T=3, pose_gradient=True, objective="frame"):
    policy, world, window, phi, target = parts
    cs = window.car_state()
    # a target path: the start pose drifting left of the car, one world unit per decision
    path = torch.tensor([[cs.x - t, cs.y + 2.0 * t, cs.heading] for t in range(T + 1)], dtype=torch.float32)
    return AttackProblem(policy=policy, world=world, window=window, phi=phi, target_frame=target, T=T, eps=0.5,
                         action_repeat=2, pose_gradient=pose_gradient, objective=objective, target_path=path)


@pytest.mark.parametrize("mode", ["closed_loop", "imagination"])
@pytest.mark.parametrize("pose_gradient", [True, False])
@pytest.mark.parametrize("objective", ["frame", "state"])
def test_attack_steps_move_the_patch_inside_the_box(problem_parts, mode, pose_gradient, objective):
    p = make_problem(problem_parts, pose_gradient=pose_gradient, objective=objective)
    p0 = init_patch((25, 30), p.eps, 1.0, seed=0, device="cpu")
    assert p0.abs().max() <= p.eps and (p0.abs() == p.eps).any()  # N(0,1) clamped, as the official code
    state = AttackState(iteration=0, patch=p0, best_patch=p0.clone(), best_loss=float("inf"), best_iteration=-1)
    problem = p if mode == "closed_loop" else LossProblem(p, imagination_loss, mode)
    state, secs = optimise_patch(problem, 3, lr=0.05, state=state, progress=False)
    assert state.iteration == 3 and len(state.losses) == 3
    assert all(np.isfinite(state.losses))
    assert state.patch.abs().max() <= p.eps + 1e-7
    assert not torch.equal(state.patch, p0), "the gradient must reach the patch"
    assert state.best_loss == min(state.losses)


def test_closed_loop_gradient_is_nonzero_and_loss_reproducible(problem_parts):
    p = make_problem(problem_parts)
    patch = init_patch((25, 30), p.eps, 1.0, seed=1, device="cpu").requires_grad_(True)
    loss, rec = p.loss(patch, 0)
    loss.backward()
    assert patch.grad is not None and patch.grad.abs().sum() > 0
    loss2, rec2 = p.loss(patch.detach(), 0)
    assert float(loss2.detach()) == pytest.approx(float(loss.detach()), rel=1e-6)  # the snapshot restores the same window
    np.testing.assert_allclose(rec.actions, rec2.actions, atol=1e-6)


def test_the_optimiser_asks_the_problem_for_each_iterations_loss():
    """optimise_patch uses a method's problem (`Problem`) only through p.loss(patch, it), for each
    iteration it in order (a resumed run from where it stopped), and p.eps for the box."""
    from advrl.attack.problem import IterationRecord

    asked = []

    class Recording:
        mode, eps = "recording", 0.2

        def loss(self, patch, it):
            asked.append(it)
            loss = ((patch - 0.3) ** 2).sum()
            return loss, IterationRecord(float(loss.detach()), np.zeros((3, 3)))

    p0 = torch.zeros(1, 1, 5, 6)
    half, _ = optimise_patch(Recording(), 3, 0.5, AttackState(0, p0, p0.clone(), float("inf"), -1), progress=False)
    full, _ = optimise_patch(Recording(), 5, 0.5, half, progress=False)
    assert asked == [0, 1, 2, 3, 4] and full.iteration == 5
    assert float(full.patch.max()) == pytest.approx(0.2), "the box is the problem's eps"


def test_the_frame_objective_and_the_exact_gradient_are_the_nominal_runs_alone(problem_parts):
    """The one conditions pass at K = 1 is the nominal attack, with Eq. 5's frame objective and the
    renderer model's exact gradient; over more runs, or with pass 1 elsewhere, one line each."""
    from advrl.attack.closed_loop import closed_loop_loss

    p = make_problem(problem_parts, objective="frame")
    patch = init_patch((25, 30), p.eps, 1.0, seed=5, device="cpu")
    runs = p.conditions(0, (25, 30))
    assert len(runs) == 1 and runs[0].window is p.window and runs[0].condition.start.nominal
    with pytest.raises(ValueError, match=r"^attack\.objective='frame' over 2 conditions: allowed only 'state' over "
                                         r"more than one \(the frame objective has the nominal run's target frame "
                                         r"alone\)$"):
        closed_loop_loss(p, patch, runs * 2)
    p.exact_gradient = True
    with pytest.raises(ValueError, match=r"^exact_gradient=True with a simulate of its own: allowed only pass 1 in "
                                         r"this process"):
        closed_loop_loss(p, patch, runs, simulate=lambda *a: None)
    loss, rec = closed_loop_loss(p, patch, runs)
    assert torch.isfinite(loss) and rec.actions.shape == (p.T, 3)


def test_resume_continues_like_an_uninterrupted_run(problem_parts):
    p = make_problem(problem_parts)
    p0 = init_patch((25, 30), p.eps, 1.0, seed=2, device="cpu")

    def fresh():
        return AttackState(iteration=0, patch=p0.clone(), best_patch=p0.clone(), best_loss=float("inf"),
                           best_iteration=-1)

    full, _ = optimise_patch(p, 4, 0.05, fresh(), progress=False)
    half, _ = optimise_patch(p, 2, 0.05, fresh(), progress=False)
    resumed, _ = optimise_patch(p, 4, 0.05, half, progress=False)
    np.testing.assert_allclose(resumed.losses, full.losses, rtol=1e-5)
    torch.testing.assert_close(resumed.patch, full.patch)


def sequential_reference_loss(p, patch):
    """The hot loop as the design sketch writes it, one decision at a time (poses from the simulator)."""
    from collections import deque

    from advrl.geometry import patch_frame_stack

    stack, poses = p.window.reset()
    hist = deque(list(poses), maxlen=len(poses))
    hidden, preds = None, []
    for _ in range(p.T):
        q = torch.tensor(np.array(hist), dtype=torch.float32)[None]
        occ = torch.tensor(p.window.occlusions)[None]
        obs = patch_frame_stack(torch.tensor(stack)[None], patch, p.phi, q[..., :3], q[..., 3], occlusion=occ)
        a = p.policy.act(obs)
        pred, _, hidden, _ = p.world.step(torch.tensor(stack[-1])[None], hidden, a)
        preds.append(pred)
        stack, poses, _, _ = p.window.step(a.detach()[0].numpy())
        hist.append(poses[-1])
    return ((torch.cat(preds) - p.target_frame[None]) ** 2).mean()


def test_batched_two_pass_equals_the_sequential_loop(problem_parts):
    p = make_problem(problem_parts, T=5, pose_gradient=False)
    p.exact_gradient = True  # the renderer model's own gradient, as the sequential loop has it
    patch = init_patch((25, 30), p.eps, 1.0, seed=3, device="cpu").requires_grad_(True)
    ref = sequential_reference_loss(p, patch)
    (g_ref,) = torch.autograd.grad(ref, patch)
    loss, _ = p.loss(patch, 0)
    (g,) = torch.autograd.grad(loss, patch)
    assert float(loss.detach()) == pytest.approx(float(ref.detach()), rel=1e-5)
    torch.testing.assert_close(g, g_ref, rtol=1e-3, atol=1e-7)
    assert g.abs().sum() > 0


@pytest.mark.parametrize("pose_gradient", [False, True])
def test_the_surrogate_gradient_keeps_the_loss_and_points_the_same_way(pose_gradient, tmp_path):
    """By default pass 2 takes the policy's frames from pass 1 (the renderer model's values) and
    the bilinear composite's gradient: the loss is the exact one, the gradient through the patch's
    values close to the area-averaged model's (the shipped policy and world model on the straight
    scenario, the main command's setting)."""
    from hydra import compose, initialize_config_dir

    from advrl.attack.setup import build_attack
    from advrl.config.schema import register_configs, validate
    from tests.conftest import REPO

    register_configs()
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["+experiment=straight", f"scenario.cache_dir={tmp_path}",
                                                        f"attack.pose_gradient={str(pose_gradient).lower()}"])
    setup = build_attack(validate(cfg), torch.device("cpu"))
    window = setup.window()
    p = setup.problem(window)
    patch = init_patch((25, 30), p.eps, 1.0, seed=3, device="cpu").requires_grad_(True)
    p.exact_gradient = True
    exact, _ = p.loss(patch, 0)
    (g_exact,) = torch.autograd.grad(exact, patch)
    p.exact_gradient = False
    loss, _ = p.loss(patch, 0)
    (g,) = torch.autograd.grad(loss, patch)
    window.close()
    assert float(loss.detach()) == float(exact.detach())
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    if not pose_gradient:  # through the patch's values: the two models' gradients agree
        cos = float((g * g_exact).sum() / (g.norm() * g_exact.norm()))
        assert cos > 0.95, cos
    # (through where the patch appears, d frame / d pose, the two sampling models differ a lot from
    # one patch to the next: neither is the renderer's, which has none)

def test_state_objective_value_is_the_simulators_path_distance(problem_parts):
    """With the state objective the loss value is the real car's mean squared distance to the target
    path (g only supplies the gradient), so the kept best patch is ranked by the simulator."""
    p = make_problem(problem_parts, T=4, objective="state")
    patch = init_patch((25, 30), p.eps, 1.0, seed=4, device="cpu").requires_grad_(True)
    loss, _ = p.loss(patch, 0)
    sim = simulate_conditions(p, patch.detach(), p.conditions(0, (25, 30)))[0]
    real = ((sim["states"][1:, :2] - p.target_path[1:, :2]) ** 2).sum(-1).mean()
    assert float(loss.detach()) == pytest.approx(float(real), rel=1e-5)
    (g,) = torch.autograd.grad(loss, patch)
    assert g.abs().sum() > 0


def chain_of(world, states, actions, transfer=None):
    """`g_chain` of one window: states (T + 1, 8), actions (T, 3), a `g_transfer` of one window
    (1, ...) of at least T steps (default: this window's) -> (T + 1, 8)."""
    if transfer is None:
        transfer = g_transfer(world, states[None], actions[None])
    return g_chain(states[None], actions[None], transfer)[0]


def test_g_chain_keeps_the_simulators_values_and_chains_g_gradients(problem_parts):
    world = problem_parts[1]
    torch.manual_seed(5)
    states = torch.randn(5, 8)
    actions = torch.rand(4, 3).requires_grad_(True)
    chain = chain_of(world, states, actions)
    torch.testing.assert_close(chain.detach(), states)  # values: the simulator's
    (grad,) = torch.autograd.grad(chain[-1, :2].sum(), actions)
    assert (grad.abs().sum(1) > 0).all(), "every earlier action moves the final position through g"
    # the last step's gradient is exactly g's own Jacobian at the true state
    a3 = actions.detach()[3:4].clone().requires_grad_(True)
    (g_ref,) = torch.autograd.grad(world.dynamics.step(states[3:4], a3)[0, :2].sum(), a3)
    torch.testing.assert_close(grad[3:4], g_ref)


def test_g_chain_gradient_is_the_sequential_autograd_chains(problem_parts):
    """The batched-Jacobian chain gives the gradient of s_{t+1} = true + g(s_t, a_t) - g(..).detach()."""
    world = problem_parts[1]
    torch.manual_seed(7)
    states = torch.randn(7, 8)
    actions = torch.rand(6, 3).requires_grad_(True)
    ref = [states[0]]
    for t in range(6):
        g_next = world.dynamics.step(ref[-1][None], actions[t:t + 1])[0]
        ref.append(states[t + 1] + g_next - g_next.detach())
    ref = torch.stack(ref)
    w = torch.randn(7, 8)
    (g_ref,) = torch.autograd.grad((ref * w).sum(), actions)
    (g,) = torch.autograd.grad((chain_of(world, states, actions) * w).sum(), actions)
    torch.testing.assert_close(g, g_ref)
    # a shorter window reuses the leading block of a longer window's transfer
    transfer = g_transfer(world, states[None], actions[None])
    short = chain_of(world, states[:4], actions[:3], transfer)
    (g_short,) = torch.autograd.grad((short * w[:4]).sum(), actions)
    (g_short_ref,) = torch.autograd.grad((chain_of(world, states[:4], actions[:3]) * w[:4]).sum(), actions)
    torch.testing.assert_close(g_short, g_short_ref)


def test_unknown_objective_is_refused(problem_parts):
    with pytest.raises(ValueError, match="objective"):
        make_problem(problem_parts, objective="latent")


def test_windowed_warp_and_out_of_view_skip_give_the_full_warps_result_and_gradient():
    from advrl.attack.closed_loop import _patch_frames
    from advrl.geometry import patch_frame_stack
    from advrl.geometry.gray import GRAY_HI, GRAY_LO
    from advrl.geometry.patch import RENDER_SUPERSAMPLE, PatchGrids, drawn_patch

    torch.manual_seed(6)
    frames = torch.rand(4, 96, 96) * (GRAY_HI - GRAY_LO) + GRAY_LO  # real frames are in range (composite clamps)
    phi = torch.tensor([[5.0, 20.0], [-5.0, 20.0], [-5.0, 10.0], [5.0, 10.0]])
    # poses: Phi ahead (in view), far away (out), behind-left (out), and partly in view
    poses = torch.tensor([[0.0, 0.0, 0.0], [500.0, 500.0, 0.0], [0.0, 80.0, 0.0], [20.0, 0.0, 0.0]],
                         requires_grad=True)
    times = torch.full((4,), 5.0)
    patch = (torch.rand(1, 1, 25, 30) * 2 - 1).requires_grad_(True)
    occ = torch.zeros(4, 96, 96)
    occ[:, 84:] = 1.0
    occ[:, 66:77, 45:51] = 0.7  # a car
    ref = patch_frame_stack(frames[None], patch, phi, poses[None], times[None], occlusion=occ[None])[0]
    place = PatchGrids(phi.numpy(), (25, 30), supersample=RENDER_SUPERSAMPLE)
    out = _patch_frames(place, phi, frames, drawn_patch(patch), poses, times, occ)
    torch.testing.assert_close(out, ref)
    assert torch.equal(out[1], frames[1]) and not torch.equal(out[0], frames[0])
    w = torch.rand_like(ref)
    g_ref = torch.autograd.grad((ref * w).sum(), (patch, poses))
    g = torch.autograd.grad((_patch_frames(place, phi, frames, drawn_patch(patch), poses, times, occ) * w).sum(),
                            (patch, poses))
    for a, b in zip(g, g_ref, strict=True):  # float32: the window's offset is folded into the homography
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_backtracking_returns_to_the_best_patch_with_a_smaller_step_and_resumes_exactly(problem_parts):
    """A loss Adam overshoots (a narrow bowl, a large step): after `patience` iterations without a
    new best the patch is the best one again and the step is decayed, down to its floor; a run
    stopped and resumed in the middle is the uninterrupted run."""
    from advrl.attack.optimise import Backtracking, IterationRecord

    def bowl(p, patch):
        loss = ((patch - 0.3) ** 2).sum() * 100
        return loss, IterationRecord(float(loss.detach()), np.zeros((p.T, 3)))

    p = LossProblem(make_problem(problem_parts), bowl, "bowl")
    p0 = init_patch((5, 6), p.eps, 1.0, seed=3, device="cpu")
    bt = Backtracking(patience=3, decay=0.5, min_fraction=1 / 8)

    def fresh():
        return AttackState(iteration=0, patch=p0.clone(), best_patch=p0.clone(), best_loss=float("inf"),
                           best_iteration=-1)

    full, _ = optimise_patch(p, 60, 0.4, fresh(), progress=False, backtracking=bt)
    assert full.backtracks, "the overshooting run must back-track"
    first = full.backtracks[0]
    assert full.losses[first] >= full.best_loss  # it back-tracked after no improvement ...
    assert full.losses[first + 1] == pytest.approx(min(full.losses[:first + 1]))  # ... to the best patch
    assert full.lr == pytest.approx(0.4 / 8)  # decayed to the floor, no further
    assert len(full.backtracks) == 3  # 0.4 -> 0.2 -> 0.1 -> 0.05; at the floor it would only replay itself
    assert full.best_loss < full.losses[0] and full.best_loss == min(full.losses)
    plain, _ = optimise_patch(p, 60, 0.4, fresh(), progress=False)
    assert not plain.backtracks and plain.lr == pytest.approx(0.4)
    half, _ = optimise_patch(p, 25, 0.4, fresh(), progress=False, backtracking=bt)
    resumed, _ = optimise_patch(p, 60, 0.4, half, progress=False, backtracking=bt)
    assert resumed.backtracks == full.backtracks
    np.testing.assert_allclose(resumed.losses, full.losses, rtol=1e-6)
    torch.testing.assert_close(resumed.patch, full.patch)


def test_restarts_try_each_start_then_go_on_from_the_best_and_resume_exactly(problem_parts):
    from advrl.attack.optimise import Backtracking, IterationRecord, Restarts

    seen = []

    def bowl(p, patch):  # records the patch each iteration starts from
        seen.append(patch.detach().clone())
        loss = ((patch - 0.3) ** 2).sum()
        return loss, IterationRecord(float(loss.detach()), np.zeros((p.T, 3)))

    p = LossProblem(make_problem(problem_parts), bowl, "bowl")
    starts = [torch.full((1, 1, 5, 6), v) for v in (-0.5, 0.29, 0.0)]  # start 1 is nearly the optimum
    rs = Restarts.share(3, 0.3, 40, init=lambda r: starts[r])
    assert (rs.count, rs.iterations) == (3, 4)
    assert [rs.phase(i) for i in (0, 3, 4, 8, 11, 12, 39)] == [0, 0, 1, 2, 2, 3, 3]

    def fresh():
        return AttackState(iteration=0, patch=starts[0].clone(), best_patch=starts[0].clone(),
                           best_loss=float("inf"), best_iteration=-1)

    full, _ = optimise_patch(p, 40, 0.01, fresh(), progress=False, backtracking=Backtracking(5), restarts=rs)
    torch.testing.assert_close(seen[4], starts[1])
    torch.testing.assert_close(seen[8], starts[2])
    assert full.best_iteration >= 4  # start 1 beat start 0 ...
    torch.testing.assert_close(seen[12], min(seen[:12], key=lambda x: float(((x - 0.3) ** 2).sum())))  # ... and goes on
    assert all(b >= 12 for b in full.backtracks), "no back-tracking while exploring"
    half, _ = optimise_patch(p, 10, 0.01, fresh(), progress=False, backtracking=Backtracking(5), restarts=rs)
    resumed, _ = optimise_patch(p, 40, 0.01, half, progress=False, backtracking=Backtracking(5), restarts=rs)
    np.testing.assert_allclose(resumed.losses, full.losses, rtol=1e-6)
    torch.testing.assert_close(resumed.patch, full.patch)
    assert Restarts.share(4, 0.4, 3).count == 1  # a tiny run: one start


def test_restarts_without_init_are_refused(problem_parts):
    from advrl.attack.optimise import Restarts

    p = make_problem(problem_parts)
    p0 = init_patch((5, 6), p.eps, 1.0, seed=0, device="cpu")
    with pytest.raises(ValueError, match="init"):
        optimise_patch(p, 2, 0.01, AttackState(0, p0, p0.clone(), float("inf"), -1), progress=False,
                       restarts=Restarts(2, 1))


def test_selection_judges_each_periods_best_patch_and_returns_the_best_judged(problem_parts, tmp_path):
    """Every `every` iterations the period's lowest-loss patch is judged; a judged success beats a
    judged failure whatever the losses, a lower judged objective breaks ties; resumed (through the
    task's saved state) equals uninterrupted."""
    from advrl.attack.optimise import IterationRecord, Selection
    from advrl.attack.state import load_state, save_state

    def bowl(p, patch):
        loss = ((patch - 0.3) ** 2).sum()
        return loss, IterationRecord(float(loss.detach()), np.zeros((p.T, 3)))

    p = LossProblem(make_problem(problem_parts), bowl, "bowl")
    p0 = torch.full((1, 1, 5, 6), -0.5)
    judged = []

    def judge(patch):  # the "world" disagrees with the loss: only patches with mean in (0, 0.1) succeed
        m = float(patch.mean())
        judged.append(patch.clone())
        return abs(m - 0.05), 0.0 < m < 0.1

    def fresh():
        return AttackState(iteration=0, patch=p0.clone(), best_patch=p0.clone(), best_loss=float("inf"),
                           best_iteration=-1)

    sel = Selection(5, judge)
    SCHEDULE = {"restarts": [1, 0], "iterations": 40, "select_every": 5}  # noqa: N806
    full, _ = optimise_patch(p, 40, 0.02, fresh(), progress=False, selection=sel)
    assert len(full.checks) == 8 and [c[0] for c in full.checks] == [4, 9, 14, 19, 24, 29, 34, 39]
    # each check judged the lowest-loss patch of its five iterations (the bowl descends: its last)
    losses = np.array(full.losses)
    assert [c[0] for c in full.checks] == [int(i * 5 + np.argmin(losses[i * 5:(i + 1) * 5])) for i in range(8)]
    successes = [c for c in full.checks if c[2]]
    assert successes and not all(c[2] for c in full.checks)
    chosen_it = min(successes, key=lambda c: c[1])[0]
    patch, it = full.returned_patch()
    assert it == chosen_it and full.chosen["success"]
    assert it != full.best_iteration  # the lowest loss (the last iteration) is not what the world judged best
    assert 0.0 < float(patch.mean()) < 0.1
    # stopped mid-period (a candidate pending) and resumed from the saved state: the same checks and patch
    class Killed(Exception):
        pass

    def save_and_die(st):
        save_state(tmp_path / "s.pt", st, "d", SCHEDULE)
        raise Killed

    with pytest.raises(Killed):
        optimise_patch(p, 40, 0.02, fresh(), progress=False, selection=sel, save=save_and_die, save_every=22)
    resumed, _ = optimise_patch(p, 40, 0.02, load_state(tmp_path / "s.pt", "d", SCHEDULE, "cpu"), progress=False,
                                selection=sel)
    assert resumed.checks == full.checks
    torch.testing.assert_close(resumed.returned_patch()[0], patch)
    assert fresh().returned_patch()[1] == -1  # nothing judged: the best by loss
    with pytest.raises(ValueError, match="Selection.every=0"):
        Selection(0, judge)


@pytest.mark.parametrize("restarts, every, first, then, resumed", [
    (1, None, 20, 40, True),   # one start: nothing depends on attack.iterations, the state continues
    (2, None, 20, 40, False),  # two starts: they switch at 5 (of 20) or 10 (of 40): afresh
    (1, None, 20, 10, False),  # the state is past the iterations asked for: afresh
    (1, 5, 20, 40, True),      # the selection's closing check at 19 is one of its period's
    (1, 3, 20, 40, False),     # ... at 19 it is not (the longer run checks at 17 and 20): afresh
])
def test_a_saved_attack_state_continues_only_where_it_gives_the_fresh_runs_numbers(
        problem_parts, tmp_path, caplog, restarts, every, first, then, resumed):
    """The task's own save_state / load_state around optimise_patch, as task=attack wires them:
    `then` iterations reached from a `first`-iteration state equal a fresh `then`-iteration run."""
    import logging

    from advrl.attack.optimise import IterationRecord, Restarts, Selection
    from advrl.attack.state import load_state, run_schedule, save_state

    def bowl(p, patch):
        loss = ((patch - 0.3) ** 2).sum()
        return loss, IterationRecord(float(loss.detach()), np.zeros((p.T, 3)))

    p = LossProblem(make_problem(problem_parts), bowl, "bowl")
    starts = [torch.full((1, 1, 5, 6), v) for v in (-0.5, 0.2)]
    selection = None if every is None else Selection(every, lambda patch: (abs(float(patch.mean()) - 0.1), False))

    def attack(iterations, run_dir):
        rs = Restarts.share(restarts, 0.5, iterations, init=lambda r: starts[r])
        schedule = run_schedule(iterations, rs, selection)
        path = run_dir / "attack_state.pt"
        state = load_state(path, "digest", schedule, "cpu")
        if state is None:
            state = AttackState(iteration=0, patch=starts[0].clone(), best_patch=starts[0].clone(),
                                best_loss=float("inf"), best_iteration=-1)
        out, _ = optimise_patch(p, iterations, 0.01, state, progress=False, restarts=rs, save_every=5,
                                selection=selection, save=lambda st: save_state(path, st, "digest", schedule))
        return out

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    attack(first, tmp_path / "a")
    with caplog.at_level(logging.WARNING):
        reached = attack(then, tmp_path / "a")
    assert ("starting afresh" in caplog.text) == (not resumed)
    fresh = attack(then, tmp_path / "b")
    assert reached.iteration == then and len(reached.losses) == then
    np.testing.assert_array_equal(reached.losses, fresh.losses)
    assert reached.checks == fresh.checks
    torch.testing.assert_close(reached.returned_patch()[0], fresh.returned_patch()[0], rtol=0, atol=0)
