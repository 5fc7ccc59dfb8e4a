"""The faster closed-loop iteration against the code it replaced (`benchmarks/base_attack.py`, the
iteration before the speed work): the same loss, gradient and actions, bit for bit; and each
replaced piece against its original (the policy's plain-function act, the tight paste window, the
one-frame composite, the shared policy forward)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import benchmarks.base_attack as base
from advrl.attack.closed_loop import _paste_on_grids, _SharedForward, simulate_conditions
from advrl.attack.optimise import AttackState, LossProblem, init_patch, optimise_patch
from advrl.geometry.gray import GRAY_HI, GRAY_LO
from advrl.geometry.patch import (
    RENDER_SUPERSAMPLE,
    PatchGrids,
    composite_window,
    drawn_patch,
    frame_patch,
)
from advrl.policy.networks import BetaActorCritic, to_env_action
from tests.attack.test_optimise import make_problem, problem_parts  # noqa: F401  (the fixture)


@pytest.fixture(autouse=True)
def one_thread():
    """The attack's default torch_threads=1: there every op is deterministic (at 2 threads some
    backward kernels sum in a varying order, the base's own imagination gradient included)."""
    from advrl.utils.device import torch_threads

    with torch_threads(1):
        yield


def _old_act(policy, obs):
    alpha, beta, _ = policy(obs)
    return to_env_action(alpha / (alpha + beta))


@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    """The main command's setting: the shipped policy and world model on the straight scenario."""
    import advrl
    from advrl.attack.setup import build_attack

    cfg = advrl.compose("+experiment=straight", f"scenario.cache_dir={tmp_path_factory.mktemp('cache')}")
    setup = build_attack(cfg, torch.device("cpu"))
    window = setup.window()
    yield setup, window
    window.close()


def _same_iteration(p, patch):
    loss_old, rec_old = base.closed_loop_loss(p, patch)
    (g_old,) = torch.autograd.grad(loss_old, patch)
    loss, rec = p.loss(patch, 0)
    (g,) = torch.autograd.grad(loss, patch)
    assert torch.equal(loss, loss_old)
    assert torch.equal(g, g_old), float((g - g_old).abs().max())
    assert np.array_equal(rec.actions, rec_old.actions)
    assert g.abs().sum() > 0


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("pose_gradient", [True, False])
@pytest.mark.parametrize("objective", ["state", "frame"])
def test_closed_loop_iteration_is_the_base_iterations_bit_for_bit(problem_parts, objective,  # noqa: F811
                                                                   pose_gradient, exact):
    p = make_problem(problem_parts, T=4, pose_gradient=pose_gradient, objective=objective)
    p.exact_gradient = exact
    _same_iteration(p, init_patch((25, 30), p.eps, 1.0, seed=11, device="cpu").requires_grad_(True))


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("objective", ["state", "frame"])
def test_imagination_is_the_base_imagination_bit_for_bit(problem_parts, objective, exact):  # noqa: F811
    from advrl.attack.optimise import imagination_loss

    p = make_problem(problem_parts, T=3, objective=objective)
    p.exact_gradient = exact
    patch = init_patch((25, 30), p.eps, 1.0, seed=13, device="cpu").requires_grad_(True)
    loss_old, rec_old = base.imagination_loss(p, patch)
    (g_old,) = torch.autograd.grad(loss_old, patch)
    loss, rec = imagination_loss(p, patch)
    (g,) = torch.autograd.grad(loss, patch)
    assert torch.equal(loss, loss_old) and torch.equal(g, g_old) and np.array_equal(rec.actions, rec_old.actions)


@pytest.mark.parametrize("pose_gradient", [True, False])
def test_the_main_commands_iteration_is_the_base_iterations_bit_for_bit(shipped, pose_gradient):
    setup, window = shipped
    p = setup.problem(window)
    p.pose_gradient = pose_gradient
    for seed in (0, 1):
        _same_iteration(p, init_patch((25, 30), p.eps, 1.0, seed=seed, device="cpu").requires_grad_(True))


def test_optimised_runs_are_the_base_runs(shipped):
    """A few Adam iterations through `optimise_patch`: the same losses and patches as the base."""
    setup, window = shipped
    p = setup.problem(window)
    runs = {}
    for mode, problem in (("base", LossProblem(p, base.closed_loop_loss, "base")), ("closed_loop", p)):
        p0 = setup.initial_patch()
        state = AttackState(0, p0, p0.clone(), float("inf"), -1)
        runs[mode], _ = optimise_patch(problem, 4, 0.1, state, progress=False)
    assert runs["base"].losses == runs["closed_loop"].losses
    assert torch.equal(runs["base"].patch, runs["closed_loop"].patch)


def test_frozen_actor_and_act_are_the_old_act_bit_for_bit():
    torch.manual_seed(0)
    policy = BetaActorCritic().eval()
    for prm in policy.parameters():
        prm.requires_grad_(False)
    actor = policy.frozen_actor()
    for b in (1, 3, 25):
        obs = torch.rand(b, 4, 96, 96) * (GRAY_HI - GRAY_LO) + GRAY_LO
        old = _old_act(policy, obs)
        assert torch.equal(policy.act(obs), old)
        with torch.inference_mode():
            assert torch.equal(actor(obs), old)
    # with a gradient, act (no value head) is the old act's gradient too
    obs = (torch.rand(5, 4, 96, 96) * 2 - 1).requires_grad_(True)
    w = torch.randn(5, 3)
    (g_old,) = torch.autograd.grad((_old_act(policy, obs) * w).sum(), obs)
    (g,) = torch.autograd.grad((policy.act(obs) * w).sum(), obs)
    assert torch.equal(g, g_old)
    with pytest.raises(ValueError, match="96, 96"):
        actor(torch.zeros(1, 4, 64, 64))


def test_tight_paste_is_the_full_windows_paste_bit_for_bit():
    """Across poses that put the patch ahead, at the frame's edges and out of view, at several
    zooms: the paste on `PatchGrids.tight`'s box equals the paste on the whole window."""
    rng = np.random.default_rng(3)
    phi = np.array([[5.0, 20.0], [-5.0, 20.0], [-5.0, 10.0], [5.0, 10.0]])
    place = PatchGrids(phi, (25, 30), supersample=RENDER_SUPERSAMPLE, cells=True)
    patch = torch.rand(1, 1, 25, 30) * 1.8 - 0.9
    framed = frame_patch(drawn_patch(patch), RENDER_SUPERSAMPLE)
    seen = 0
    for _ in range(60):
        pose = np.array([[rng.uniform(-25, 25), rng.uniform(-30, 30), rng.uniform(-np.pi, np.pi)]])
        t = np.array([rng.choice([0.2, 0.6, 5.0])])
        frame = torch.rand(1, 96, 96) * (GRAY_HI - GRAY_LO) + GRAY_LO
        occ = torch.zeros(1, 96, 96)
        occ[:, 84:] = 1.0
        occ[:, 66:77, 45:51] = 0.7
        with torch.no_grad():
            grid, origin, in_view = place(pose, t)
            full = _paste_on_grids(frame, framed, grid, origin, in_view, occ, RENDER_SUPERSAMPLE)
            grid_t, origin_t, in_view_t = place.tight(pose, t)
            tight = _paste_on_grids(frame, framed, grid_t, origin_t, in_view_t, occ, RENDER_SUPERSAMPLE)
        assert torch.equal(tight, full)
        if in_view[0]:
            assert in_view_t[0] and grid_t.shape[1] * grid_t.shape[2] <= grid.shape[1] * grid.shape[2]
            seen += not torch.equal(full, frame)
        else:
            assert not in_view_t[0]
    assert seen >= 10, "the poses must put the patch in view often"


def test_one_frame_composite_is_the_gathered_composite_bit_for_bit():
    torch.manual_seed(4)
    frames = torch.rand(1, 1, 96, 96) * (GRAY_HI - GRAY_LO) + GRAY_LO
    warped, mask = torch.rand(1, 1, 30, 20) * 2 - 1, torch.rand(1, 1, 30, 20)
    occ = (torch.rand(1, 1, 96, 96) > 0.8).float()
    origins = torch.tensor([[70, 50]])
    with torch.no_grad():
        fast = composite_window(frames, warped, mask, origins, occlusion=occ)
    # with a gradient the window is gathered and scattered back (the original path)
    gathered = composite_window(frames, warped.requires_grad_(True), mask, origins, occlusion=occ)
    assert torch.equal(fast, gathered.detach())
    assert not torch.equal(fast, frames)


@pytest.mark.parametrize("channels_last", [0, 2])
def test_the_shared_forward_gives_two_forwards_gradients_bit_for_bit(channels_last):
    """Two frame sequences equal in value, each with its own gradient: one policy forward on their
    stacks (`_SharedForward`) gives the gradients of two forwards through `_stacks`."""
    from advrl.attack.closed_loop import _stacks

    torch.manual_seed(5)
    policy = BetaActorCritic().eval()
    for prm in policy.parameters():
        prm.requires_grad_(False)
    T, k = 6, 4
    if channels_last > policy.channels_last_layers(T):
        pytest.skip("this backend sums those layers otherwise in the channels-last layout")
    f = torch.rand(T + k - 1, 96, 96) * 2 - 1
    u = torch.randn(T + k - 1, 96, 96, requires_grad=True)
    v = torch.randn(T + k - 1, 96, 96, requires_grad=True)
    w1, w2 = torch.randn(T, 3), torch.randn(T, 3)

    def inputs():  # two inputs equal to f in value, each with its own gradient
        return f + (u - u.detach()), f + (v * 2 - (v * 2).detach())

    f1, f2 = inputs()
    ref = torch.autograd.grad((policy.act(_stacks(f1, T, k)) * w1).sum() + (policy.act(_stacks(f2, T, k)) * w2).sum(),
                              (u, v))
    leaf = _stacks(f, T, k, channels_last=bool(channels_last)).requires_grad_(True)
    graph = (leaf, policy.act(leaf, channels_last=channels_last))
    f1, f2 = inputs()
    a1, a2 = _SharedForward.apply(f1, graph, k), _SharedForward.apply(f2, graph, k)
    assert torch.equal(a1, policy.act(_stacks(f, T, k))) and torch.equal(a2, a1)
    got = torch.autograd.grad((a1 * w1).sum() + (a2 * w2).sum(), (u, v))
    for a, b in zip(got, ref, strict=True):
        assert torch.equal(a, b)


def test_simulator_pass_keeps_the_placement_only_when_asked(problem_parts):  # noqa: F811
    p = make_problem(problem_parts, T=3)
    patch = init_patch((25, 30), p.eps, 1.0, seed=12, device="cpu")
    runs = p.conditions(0, (25, 30))
    (lean,), (kept,) = simulate_conditions(p, patch, runs), simulate_conditions(p, patch, runs, keep_grids=True)
    assert "grids" not in lean and kept["grids"].shape[0] == kept["patched"].shape[0]
    for key in ("frames", "patched", "states", "occlusions"):
        assert torch.equal(lean[key], kept[key])
    assert np.array_equal(lean["actions"], kept["actions"])
    # the kept grids paste pass 1's frames
    k = kept["frames"].shape[0] - p.T
    again = _paste_on_grids(kept["frames"][:p.T + k - 1], frame_patch(drawn_patch(patch), RENDER_SUPERSAMPLE),
                            kept["grids"], kept["origins"], kept["in_view"], kept["occlusions"][:p.T + k - 1],
                            RENDER_SUPERSAMPLE)
    assert torch.equal(again, kept["patched"])


def test_channels_last_layers_give_the_same_numbers_on_other_observations():
    """The layers `channels_last_layers` finds give act's numbers and input gradient bit for bit on
    observations it did not check (the backend's order of sums depends on the shapes, not the
    values); the batched pass uses them (`AttackProblem.batched_actor`)."""
    torch.manual_seed(8)
    policy = BetaActorCritic().eval()
    for prm in policy.parameters():
        prm.requires_grad_(False)
    n = policy.channels_last_layers(7)
    assert 0 <= n <= 3
    for _ in range(3):
        x = (torch.rand(7, 4, 96, 96) * (GRAY_HI - GRAY_LO) + GRAY_LO).requires_grad_(True)
        w = torch.randn(7, 3)
        a0 = policy.act(x)
        (g0,) = torch.autograd.grad((a0 * w).sum(), x)
        a = policy.act(x, channels_last=n)
        (g,) = torch.autograd.grad((a * w).sum(), x)
        assert torch.equal(a, a0) and torch.equal(g, g0)


def test_the_batched_actor_is_checked_once_and_can_be_turned_off(problem_parts):  # noqa: F811
    p = make_problem(problem_parts, T=4)
    act = p.batched_actor(4)
    assert p.batched_actor(4) is act
    n = p.policy.channels_last_layers(4)
    assert (getattr(act, "keywords", {}).get("channels_last", 0)) == n
    p.channels_last = False
    p._batched.clear()
    assert p.batched_actor(4) == p.policy.act


def test_the_benchs_phase_timer_changes_no_number_and_times_only_pass_1(problem_parts):  # noqa: F811
    """`benchmarks/bench_attack.PhaseTimer` (make bench's per-phase table) wraps pass 1's pieces:
    the same loss and gradient under it, its inner phases inside pass 1's time, pass 2's pastes
    not counted as pass 1's, and every wrapped function back in place after it."""
    import advrl.attack.closed_loop as CL
    from advrl.envs.window import EpisodeWindow
    from benchmarks.bench_attack import PhaseTimer

    p = make_problem(problem_parts, T=4)
    patch = init_patch((25, 30), p.eps, 1.0, seed=3, device="cpu").requires_grad_(True)
    loss0, _ = p.loss(patch, 0)
    (g0,) = torch.autograd.grad(loss0, patch)
    originals = (CL.simulate_conditions, CL._paste_on_grids, EpisodeWindow.step, PatchGrids.tight, p.actor)
    with PhaseTimer(p) as timer:
        loss, _ = p.loss(patch, 0)
        (g,) = torch.autograd.grad(loss, patch)
        pasted = dict(timer.seconds)["pass 1: patch placement and paste"]
        (sim,) = CL.simulate_conditions(p, patch.detach(), p.conditions(0, (25, 30)))  # (timed: pass 1)
        place = p.patch_grids((25, 30))
        grids, origins, in_view = place(sim["poses"].numpy(), sim["times"].numpy())
        after_pass_1 = dict(timer.seconds)
        CL._paste_on_grids(sim["frames"], frame_patch(drawn_patch(patch), place.supersample), grids, origins, in_view,
                           sim["occlusions"], place.supersample)  # outside pass 1, as pass 2's pastes
    assert torch.equal(loss, loss0) and torch.equal(g, g0)
    s = timer.seconds
    assert s == after_pass_1  # the paste outside pass 1 was not timed
    assert s["pass 1: patch placement and paste"] > pasted  # the second pass 1's were
    inner = [v for name, v in s.items() if name.startswith("pass 1: ")]
    assert {"pass 1", "pass 1: simulator (physics, render)", "pass 1: policy (batch K, no gradient)",
            "pass 1: patch placement and paste"} <= set(s)
    assert all(v > 0 for v in inner) and sum(inner) < s["pass 1"]
    assert (CL.simulate_conditions, CL._paste_on_grids, EpisodeWindow.step, PatchGrids.tight, p.actor) == originals


def test_the_benchs_policy_floor_runs_every_call_and_its_backward_reaches_the_first_frames():
    """`benchmarks/bench_attack.policy_chain` (make bench's sequential floor of the unrolled model):
    T calls at batch 1, each on a stack whose newest frame depends on the last action, and a
    backward that reaches the leaf frames (the timed backward is the attack's kind, to the frames)."""
    from benchmarks.bench_attack import policy_chain

    calls = []
    w = torch.linspace(-1e-3, 1e-3, 4 * 96 * 96).reshape(1, 4, 96, 96)  # tanh not saturated

    def act(x):
        calls.append(tuple(x.shape))
        return torch.tanh((x * w).sum((1, 2, 3)))[:, None].expand(-1, 3)

    start = torch.rand(1, 4, 96, 96, generator=torch.Generator().manual_seed(0))
    total, frames = policy_chain(act, start, 5)
    total.backward()
    assert calls == [(1, 4, 96, 96)] * 5
    assert frames.grad is not None and bool((frames.grad != 0).all(dim=(2, 3)).any())
    seen = []
    policy_chain(lambda x: seen.append(x) or act(x), start, 3)
    assert seen[2][0, -1].grad_fn is not None and not torch.equal(seen[2][0, -1], seen[1][0, -1])
