"""attack.mode=digital, the upper bound: a patch per decision pasted into the observed frames, on
tiny seeded problems (tests/attack/test_optimise.py's), and its CLI smoke."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from advrl.attack.closed_loop import frame_rows, simulate_conditions
from advrl.attack.digital import (
    DigitalProblem,
    check_digital_patches,
    digital_judge,
    digital_patches,
    digital_rollout,
)
from advrl.attack.optimise import AttackState, init_patch, optimise_patch
from advrl.config.schema import AttackConfig, ConfigError, EotConfig
from tests.attack.test_optimise import make_problem, problem_parts  # noqa: F401 (the fixture)


def problem(parts, **settings):
    """`make_problem` with its target path from the window's start (the window reset first: the
    path starts from the car's state, wherever an earlier test left it)."""
    parts[2].reset()
    return make_problem(parts, **settings)


def fresh(patch):
    return AttackState(iteration=0, patch=patch, best_patch=patch.clone(), best_loss=float("inf"), best_iteration=-1)


def test_each_frame_shows_the_patch_of_the_decision_whose_stack_first_shows_it():
    """Frame j of a run (the start stack's k, then one per decision) shows decision j - k + 1's
    patch, the start stack's earlier frames decision 0's; one patch is every frame's, not copied."""
    T, k = 4, 3
    x = torch.arange(T, dtype=torch.float32).reshape(T, 1, 1, 1)
    rows = frame_rows(x, T + k - 1, k)
    assert rows.flatten().tolist() == [0, 0, 0, 1, 2, 3]
    one = torch.ones(1, 1, 2, 2)
    assert frame_rows(one, T + k - 1, k) is one


@pytest.mark.parametrize("objective", ["state", "frame"])
@pytest.mark.parametrize("pose_gradient", [True, False])
def test_at_one_decision_the_digital_attack_is_the_physical_one(problem_parts, objective, pose_gradient):  # noqa: F811
    p = problem(problem_parts, T=1, objective=objective, pose_gradient=pose_gradient)
    patch = init_patch((25, 30), p.eps, 1.0, seed=2, device="cpu").requires_grad_(True)
    physical, _ = p.loss(patch, 0)
    (g_physical,) = torch.autograd.grad(physical, patch)
    digital, _ = DigitalProblem(p).loss(patch, 0)
    (g_digital,) = torch.autograd.grad(digital, patch)
    assert torch.equal(digital, physical)
    assert torch.equal(g_digital, g_physical) and g_physical.abs().sum() > 0


@pytest.mark.parametrize("exact_gradient", [False, True])
def test_the_same_patch_at_every_decision_is_the_physical_patch(problem_parts, exact_gradient):  # noqa: F811
    """T equal per-decision patches show the policy the physical patch's frames: the same loss, and
    the gradients of the T patches add up to the physical patch's."""
    p = problem(problem_parts, T=4, objective="state")
    p.exact_gradient = exact_gradient
    patch = init_patch((25, 30), p.eps, 1.0, seed=3, device="cpu").requires_grad_(True)
    physical, rec = p.loss(patch, 0)
    (g_physical,) = torch.autograd.grad(physical, patch)
    patches = digital_patches(patch, p.T).requires_grad_(True)
    digital, rec_d = DigitalProblem(p).loss(patches, 0)
    (g_digital,) = torch.autograd.grad(digital, patches)
    p.exact_gradient = False
    assert float(digital.detach()) == float(physical.detach()) and np.array_equal(rec.actions, rec_d.actions)
    torch.testing.assert_close(g_digital.sum(0, keepdim=True), g_physical, rtol=1e-4, atol=1e-6)
    assert (g_digital.flatten(1).abs().sum(1) > 0).sum() >= 2, "more than one decision's patch moves the loss"


def test_each_decisions_patch_is_pasted_into_its_own_frames(problem_parts):  # noqa: F811
    """Pass 1 pastes decision t's patch on the frame decision t's stack first shows: changing a later
    decision's patch leaves the earlier frames as they were and changes the ones it is on."""
    p = problem(problem_parts, T=3, objective="state")
    base = digital_patches(init_patch((25, 30), p.eps, 1.0, seed=4, device="cpu"), p.T)
    other = base.clone()
    other[2] = -other[2]
    runs = p.conditions(0, (25, 30))
    a, b = (simulate_conditions(p, x, runs)[0] for x in (base, other))
    k = a["frames"].shape[0] - p.T
    assert torch.equal(a["patched"][:k + 1], b["patched"][:k + 1]), "the frames of decisions 0 and 1"
    assert not torch.equal(a["patched"][k + 1], b["patched"][k + 1]), "decision 2's frame shows its own patch"


def test_the_digital_attack_optimises_a_patch_per_decision_within_eps_and_does_no_worse(problem_parts):  # noqa: F811
    """From the physical start at every decision, a few Adam steps: the per-decision patches part
    from one another, each stays within +-eps, and where the gradient descends the simulator's
    loss (T 6 here: at T 4 the tiny random g's gradient climbs it for both attacks, and the
    digital one, with T times the free pixels, climbs faster) the loss is no higher than the
    physical attack's after the same steps from the same start: an upper bound does no worse."""
    p = problem(problem_parts, T=6, objective="state", pose_gradient=False)
    p0 = init_patch((25, 30), p.eps, 1.0, seed=0, device="cpu")
    steps, lr = 6, 0.05
    physical, _ = optimise_patch(p, steps, lr, fresh(p0), progress=False)
    digital, _ = optimise_patch(DigitalProblem(p), steps, lr, fresh(digital_patches(p0, p.T)), progress=False)
    out = digital.patch
    assert out.shape == (p.T, 1, 25, 30) and float(out.abs().max()) <= p.eps + 1e-7
    assert all(not torch.equal(out[i], out[j]) for i in range(p.T) for j in range(i + 1, p.T))
    assert digital.losses[0] == physical.losses[0], "the same start"
    assert physical.losses[-1] < physical.losses[0], "the gradient descends here"
    assert digital.best_loss <= physical.best_loss
    assert digital.losses[-1] <= physical.losses[-1]


def test_the_digital_judge_rolls_the_patches_out_in_the_observations(problem_parts):  # noqa: F811
    """The judge's rollout is the pass's (its final pose the simulator's state at the window's
    end), judged against the target: the state objective on its poses, success by the radius."""
    p = problem(problem_parts, T=3, objective="state")
    patches = digital_patches(init_patch((25, 30), p.eps, 1.0, seed=6, device="cpu"), p.T)
    patches[1] = -patches[1]
    sim = simulate_conditions(p, patches, p.conditions(0, (25, 30)))[0]
    rolled = digital_rollout(p, p.window, patches)
    assert rolled.poses.shape == (p.T + 1, 4) and rolled.patched.shape == (p.T, 96, 96)
    np.testing.assert_allclose(rolled.poses[-1, :2], sim["states"][-1, :2].numpy(), atol=1e-5)
    assert len(rolled.rewards) == rolled.decisions == p.T
    target = p.target_path[-1].numpy()
    loss, success, distance = digital_judge(p, p.window, target, radius=1e6)(patches)
    assert distance == pytest.approx(float(np.hypot(*(rolled.poses[-1, :2] - target[:2]))))
    real = float(((torch.as_tensor(rolled.poses[1:, :2], dtype=torch.float32) - p.target_path[1:, :2]) ** 2)
                 .sum(-1).mean())
    assert loss == pytest.approx(real) and success
    assert not digital_judge(p, p.window, target, radius=1e-6)(patches)[1]


def test_bad_digital_input_is_one_line(problem_parts):  # noqa: F811
    with pytest.raises(ConfigError, match=r"^attack\.mode=digital with attack\.eot\.samples=4: the digital upper bound "
                                          r"is one condition's .*allowed attack\.eot\.samples=1$"):
        AttackConfig(mode="digital", eot=EotConfig(samples=4))
    p = problem(problem_parts, T=3, objective="state")
    with pytest.raises(ValueError, match=r"^digital patches of shape \(1, 1, 25, 30\): allowed \(3, 1, h, w\)"):
        DigitalProblem(p).loss(torch.zeros(1, 1, 25, 30), 0)
    with pytest.raises(ValueError, match=r"^digital patches reach 0\.7: allowed finite values within "
                                         r"\+-attack\.eps=0\.5$"):
        check_digital_patches(torch.full((3, 1, 25, 30), 0.7), 3, 0.5)
    assert "\n" not in str(pytest.raises(ValueError, check_digital_patches, torch.zeros(2, 1, 4, 4), 3, 0.5).value)


@pytest.mark.slow  # a CLI smoke; the in-process tests above cover the mechanism in the default run
def test_the_digital_attack_from_the_command_line_writes_its_metrics(tmp_path):
    """+experiment=smoke attack.mode=digital: a patch per decision, judged in the observations."""
    from tests.attack.test_untargeted import run_smoke

    m = run_smoke(tmp_path, "attack.mode=digital")
    assert m["mode"] == "digital" and m["digital"]["patches"] == m["T"] == 10
    assert isinstance(m["runs"]["attack"]["success"], bool) and m["margin"]["n"] == 0
    assert np.load(tmp_path / "run" / "digital_patches.npy").shape == (10, 25, 30)
    assert m["selection"]["by"] == "physical" and m["selection"]["checks"] == 1
