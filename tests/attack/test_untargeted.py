"""attack.objective=untargeted: the benign path's deviation maximised, on tiny seeded problems
(tests/attack/test_optimise.py's), and its CLI smoke."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import pytest
import torch

from advrl.attack.closed_loop import simulate_conditions
from advrl.attack.optimise import AttackProblem, AttackState, init_patch, optimise_patch
from advrl.attack.setup import check_world
from advrl.config.schema import AttackConfig, ConfigError, EotConfig
from advrl.eval.objective import state_loss, untargeted_loss
from advrl.eval.window_rollout import rollout_window
from tests.attack.test_optimise import make_problem, problem_parts  # noqa: F401 (the fixture)
from tests.conftest import REPO


def untargeted_problem(parts, T=4):
    """The tiny problem with the untargeted objective, its benign path the unpatched rollout's
    (the window reset first: the target path starts from the car's state)."""
    parts[2].reset()
    p = make_problem(parts, T=T, objective="state")
    benign = rollout_window(p.window, p.policy, T)
    p.objective, p.benign_path = "untargeted", torch.as_tensor(benign.poses[:, :3], dtype=torch.float32)
    return p


def deviation(p, patch) -> float:
    """The simulator's car's mean squared distance from the benign path with `patch` in its frames."""
    sim = simulate_conditions(p, patch, p.conditions(0, tuple(patch.shape[-2:])))[0]
    return float(state_loss(sim["states"][1:, :2], p.benign_path))


def test_the_untargeted_loss_falls_as_the_car_leaves_the_benign_path():
    benign = torch.tensor([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 2.0, 0.0], [0.0, 3.0, 0.0]])
    losses = [float(untargeted_loss(benign[1:, :2] + torch.tensor([d, 0.0]), benign)) for d in (0.0, 0.5, 1.0, 3.0)]
    assert losses[0] == 0.0 and all(a > b for a, b in zip(losses, losses[1:], strict=False))
    assert losses[-1] == pytest.approx(-9.0)


def test_the_untargeted_loss_is_minus_the_simulators_deviation_and_the_optimiser_grows_it(problem_parts):  # noqa: F811
    p = untargeted_problem(problem_parts)
    p0 = init_patch((25, 30), p.eps, 1.0, seed=0, device="cpu")
    loss, _ = p.loss(p0.clone().requires_grad_(True), 0)
    assert float(loss.detach()) == pytest.approx(-deviation(p, p0), rel=1e-4, abs=1e-6)
    state = AttackState(iteration=0, patch=p0, best_patch=p0.clone(), best_loss=float("inf"), best_iteration=-1)
    state, _ = optimise_patch(p, 6, 0.05, state, progress=False)
    assert state.best_loss < state.losses[0]
    assert deviation(p, state.best_patch) > deviation(p, p0)


def test_the_unrolled_model_maximises_the_deviation_too(problem_parts):  # noqa: F811
    """attack.mode=imagination with the untargeted objective: minus the state objective of the same
    imagined path, measured against the benign path (here the target path, to compare)."""
    from advrl.attack.optimise import imagination_loss

    p = untargeted_problem(problem_parts)
    patch = init_patch((25, 30), p.eps, 1.0, seed=2, device="cpu").requires_grad_(True)
    targeted, _ = imagination_loss(dataclasses.replace(p, objective="state"), patch)
    untargeted, _ = imagination_loss(dataclasses.replace(p, benign_path=p.target_path), patch)
    assert float(untargeted.detach()) == pytest.approx(-float(targeted.detach()), rel=1e-6)
    (g,) = torch.autograd.grad(untargeted, patch)
    assert g.abs().sum() > 0


def test_untargeted_needs_the_benign_path_and_g(problem_parts):  # noqa: F811
    policy, world, window, phi, target = problem_parts
    with pytest.raises(ValueError, match=r"^attack\.objective=untargeted needs the benign path and a world model with "
                                         r"g \(dynamics\)$"):
        AttackProblem(policy=policy, world=world, window=window, phi=phi, target_frame=target, T=3, eps=0.5,
                      action_repeat=2, objective="untargeted")

    class NoDynamics:
        dynamics, mdrnn = None, object()

    class Cfg:
        attack = AttackConfig(objective="untargeted", pose_gradient=False)

    with pytest.raises(ConfigError, match=r"^world_model: the world model has no car dynamics g \(dynamics\.pt\), "
                                          r"which attack\.objective=untargeted need"):
        check_world(NoDynamics(), Cfg())


def test_untargeted_is_one_condition_and_gradient_based():
    """Over conditions (attack.eot) and in the gradient-free search it is refused, one line each."""
    assert AttackConfig(objective="untargeted").objective == "untargeted"
    with pytest.raises(ConfigError, match=r"^attack\.objective='untargeted' with attack\.eot\.samples=2"):
        AttackConfig(objective="untargeted", eot=EotConfig(samples=2))
    with pytest.raises(ConfigError, match=r"^attack\.objective='untargeted' with attack\.mode=search"):
        AttackConfig(objective="untargeted", mode="search")


def test_the_judge_scores_an_untargeted_rollout_by_its_deviation(problem_parts):  # noqa: F811
    """`world_judge`'s objective for attack.objective=untargeted: minus the rollout's mean squared
    distance from the benign path (here the benign rollout itself, against that path moved one
    unit: -1); success stays the target's."""
    from advrl.eval.patch_eval import world_judge

    p = untargeted_problem(problem_parts)
    moved = p.benign_path + torch.tensor([1.0, 0.0, 0.0])
    target = p.target_path[-1].numpy()
    judge = world_judge(p.window, p.policy, p.T, None, "untargeted", p.target_path, target, 1e6, p.target_frame,
                        p.world, benign_path=moved)
    loss, success, _ = judge(None)  # no patch: the benign rollout
    assert loss == pytest.approx(-1.0, rel=1e-5) and success
    far = world_judge(p.window, p.policy, p.T, None, "untargeted", p.target_path, target, 1e-6, p.target_frame,
                      p.world, benign_path=moved)
    assert not far(None)[1]


def run_smoke(tmp_path, *overrides) -> dict:
    """`+experiment=smoke` with `overrides` from the command line (its scenario cached under
    tmp_path): its metrics.json."""
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    run_dir = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "advrl.run", "+experiment=smoke", "attack.iterations=2",
                        f"scenario.cache_dir={tmp_path / 'cache'}", f"hydra.run.dir={run_dir}", *overrides],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads((run_dir / "metrics.json").read_text())


@pytest.mark.slow  # a CLI smoke; the in-process tests above cover the mechanism in the default run
def test_the_untargeted_attack_from_the_command_line_writes_its_metrics(tmp_path):
    m = run_smoke(tmp_path, "attack.objective=untargeted")
    assert m["objective"] == "untargeted" and m["lr"] == 0.1
    attack = m["runs"]["attack"]
    assert isinstance(attack["success"], bool), "success is still the target's"
    assert attack["benign_end_distance"] >= 0.0 and attack["target_distance"] >= 0.0
