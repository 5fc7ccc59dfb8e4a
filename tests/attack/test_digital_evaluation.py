"""attack.mode=digital's evaluation (`evaluate_digital`): each renderer's benign and random-patch
rollouts, and the digital rollout as the attacked one, with no physical attacked rollout made
only to be replaced; on tests/attack/test_optimise.py's tiny seeded problem."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch

from advrl.attack import digital
from advrl.attack.digital import digital_patches, evaluate_digital
from advrl.attack.optimise import init_patch
from advrl.eval import patch_eval
from advrl.eval.patch_eval import evaluate_runs, random_patches, rollout_summary
from tests.attack.test_digital import problem
from tests.attack.test_optimise import problem_parts  # noqa: F401 (the fixture)

RANDOMS = 2


def digital_setup(p, typed_cfg):
    """An `AttackSetup`'s parts `evaluate_digital` reads, around the problem `p`; the random patches
    lie on the ground 10 units further left than `p`'s Phi (beside the road; `p`'s is on it)."""
    cfg = typed_cfg([f"eval.random_patches={RANDOMS}", "attack.patch_hw=[25,30]", f"attack.eps={p.eps}"])
    phi = p.phi.numpy().astype(np.float64)
    left = (phi[1] - phi[0]) / np.linalg.norm(phi[1] - phi[0])
    return SimpleNamespace(cfg=cfg, scenario=SimpleNamespace(T=p.T, phi=phi + 10 * left),
                           target=SimpleNamespace(pose=p.target_path[-1].numpy()), policy=p.policy,
                           target_frame=p.target_frame, world=p.world, device=torch.device("cpu"),
                           problem=lambda window: p)


def test_the_digital_evaluation_rolls_out_no_attacked_patch_it_replaces(problem_parts, typed_cfg,  # noqa: F811
                                                                        monkeypatch):
    """Per renderer: the benign rollout, the random patches' and the digital one; the metrics
    those give are the ones of the benign and random rollouts beside a physical attacked one."""
    p = problem(problem_parts, T=3, objective="state")
    setup = digital_setup(p, typed_cfg)
    patches = digital_patches(init_patch((25, 30), p.eps, 1.0, seed=7, device="cpu"), p.T)
    patches[1] = -patches[1]
    cfg = setup.cfg
    randoms = random_patches((25, 30), p.eps, RANDOMS, cfg.seed, setup.device)
    R = cfg.eval.success_radius
    # the blocks as they were: evaluate_runs with decision 0's patch, its attacked run then replaced
    expected = {}
    for how in ("composite", "physical"):
        runs, rolled = evaluate_runs(p.window, p.policy, p.T, patches[:1], randoms, setup.scenario.phi, how,
                                     setup.target.pose, R, p.target_frame, p.world)
        runs["attack"] = rollout_summary(digital.digital_rollout(p, p.window, patches), rolled["judge"])
        expected[how] = runs

    window_rollouts, digital_rollouts = [], []
    plain_rollout, plain_digital = patch_eval.rollout_window, digital.digital_rollout
    monkeypatch.setattr(patch_eval, "rollout_window",
                        lambda *a, **k: window_rollouts.append(a[3] if len(a) > 3 else None) or plain_rollout(*a, **k))
    monkeypatch.setattr(digital, "digital_rollout",
                        lambda *a, **k: digital_rollouts.append(1) or plain_digital(*a, **k))
    ev = evaluate_digital(setup, p.window, p.window, patches)

    assert len(window_rollouts) == 2 * (1 + RANDOMS), "per renderer: the benign rollout and the random patches'"
    assert window_rollouts.count(None) == 2, "one benign rollout per renderer"
    assert all(not torch.equal(x, patches[:1]) for x in window_rollouts if x is not None), "no decision 0 patch"
    assert len(digital_rollouts) == 2, "the attacked rollout: the digital one, per renderer"
    assert ev.runs_composite == expected["composite"] and ev.runs == expected["physical"]
    assert ev.rollouts["attack"].patched.shape == (p.T, 96, 96)
