"""The Python API gives the CLI's numbers, and the README's example runs as written."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from tests.conftest import REPO
from tests.test_attack_cli import attack_args, numbers, run_cli, tiny_world  # noqa: F401  (fixture)


def test_the_api_gives_the_clis_metrics_for_the_same_overrides(tmp_path, tiny_world):  # noqa: F811
    import advrl

    cache = tmp_path / "cache"
    args = attack_args(tmp_path / "cli", tiny_world, cache, iterations=4)
    p = run_cli(args)
    assert p.returncode == 0, p.stderr[-3000:]
    cli = numbers(tmp_path / "cli")

    cfg = advrl.compose(*[a for a in args if not a.startswith("hydra.")])
    torch.manual_seed(cfg.seed)  # what the CLI seeds (nothing of the attack draws from it)
    with advrl.PhysicalPatchAttack(cfg) as attack:
        result = attack.generate(progress=False)
        metrics = attack.metrics(result, attack.evaluate(result.patch))
    metrics.pop("timing")
    assert json.loads(json.dumps(metrics)) == cli
    np.testing.assert_array_equal(result.patch[0, 0].numpy(), np.load(tmp_path / "cli" / "patch.npy"))
    assert result.iterations_run == 4 and result.iteration == cli["best_iteration"]


def test_the_loaders_and_the_scenario_finder_take_the_clis_defaults(tmp_path):
    import advrl
    from advrl.config.schema import Config

    cfg = advrl.compose(f"scenario.cache_dir={tmp_path}", "attack.T=10", "scenario.max_decisions=120")
    assert Config().scenario.placement == cfg.scenario.placement and Config().attack.eps == cfg.attack.eps
    policy = advrl.load_policy(cfg)
    assert not any(p.requires_grad for p in policy.parameters())
    world = advrl.load_world_model(cfg)
    assert world.dynamics is not None and world.repeat == 1
    scn, tgt = advrl.find_scenario("straight", 6, cfg, policy=policy)
    assert scn.T == 10 and scn.seed == 6 and abs(scn.heading_change) < 0.15 and tgt.trajectory.shape == (11, 3)


def test_the_readme_example_runs_as_written(tmp_path, tiny_world, monkeypatch):  # noqa: F811
    """The README's Python block, with the overrides of a tiny run appended to its compose call and
    its iterations cut to 2; run in a directory of its own, where its `save` writes."""
    text = (REPO / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "the README has no Python example"
    code = blocks[0]
    tiny = (f'"attack.T=10", "eval.random_patches=1", "eval.margin=false", "eval.robust.conditions=0", '
            f'"world_model.checkpoint={tiny_world}", "scenario.cache_dir={tmp_path / "cache"}", "attack.iterations=2"')
    code, n = re.subn(r"iterations=\d+", "iterations=2", code)
    assert n == 1, "the example sets its iterations by keyword"
    code, n = re.subn(r'advrl\.compose\((.*?)\)', lambda m: f"advrl.compose({m.group(1)}, {tiny})", code, count=1)
    assert n == 1, "the example composes its config with advrl.compose(...)"
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert "metrics" in namespace and {"runs", "runs_composite", "margin"} <= set(namespace["metrics"])
    assert namespace["result"].iterations_run == 2
    assert (tmp_path / "runs" / "straight" / "metrics.json").is_file()


# --- the API that takes objects -----------------------------------------------------------------
def _tiny(world, *extra):
    """A tiny attack's overrides: T=10, two iterations, one random patch, no margin check, no
    held-out conditions."""
    return ["+experiment=straight", "attack.T=10", "attack.iterations=2", "attack.lr=0.05", "attack.select_every=2",
            "eval.random_patches=1", "eval.margin=false", "eval.robust.conditions=0",
            f"world_model.checkpoint={world}", *extra]


def _numbers(metrics):
    """What an attack computed, less its timing and how its inputs were named."""
    return {k: v for k, v in json.loads(json.dumps(metrics)).items()
            if k not in ("timing", "policy", "policy_checkpoint", "world_model", "inputs", "digest")}


def test_the_object_api_gives_the_configs_numbers_writes_the_run_and_nothing_in_the_cwd(tmp_path, tiny_world,  # noqa: F811
                                                                                       monkeypatch, capsys):
    """PhysicalPatchAttack(policy, world_model, scenario, **keywords) is the attack `from_config`
    builds for the same settings: the same numbers; `save(run_dir)` writes what the CLI writes;
    the scenario cache goes to the user's cache directory and nothing lands in the working one."""
    import advrl
    from advrl.attack.report import print_summary, read_attack_run

    cwd, xdg = tmp_path / "cwd", tmp_path / "xdg"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    monkeypatch.setenv("XDG_CACHE_HOME", str(xdg))
    cfg = advrl.compose(*_tiny(tiny_world))
    with advrl.PhysicalPatchAttack.from_config(cfg) as attack:
        result = attack.generate(progress=False)
        by_config = attack.save(tmp_path / "config_run")
    base = advrl.compose("+experiment=straight", f"world_model.checkpoint={tiny_world}", "attack.T=10")
    policy, world = advrl.load_policy(base), advrl.load_world_model(base)
    scenario = advrl.find_scenario("straight", cfg.scenario.seed, base, policy=policy)
    with advrl.PhysicalPatchAttack(policy, world, scenario, config=base, iterations=2, lr=0.05, select_every=2,
                                   eval={"random_patches": 1, "margin": False, "robust": {"conditions": 0}}) as attack:
        assert attack.cfg.attack.iterations == 2 and attack.cfg.eval.margin is False and attack.cfg.attack.T == 10
        objects = attack.generate(progress=False)
        metrics = attack.save(tmp_path / "object_run")
    assert _numbers(metrics) == _numbers(by_config)
    torch.testing.assert_close(objects.patch, result.patch, rtol=0, atol=0)
    assert metrics["margin"] == {"skipped": "eval.margin=false", "cases": [], "succeeded": 0, "n": 0}
    assert metrics["robust"] is None and metrics["policy_checkpoint"] == "object:BetaActorCritic"
    run = tmp_path / "object_run"
    print_summary(metrics, run)
    assert "margin: not checked (eval.margin=false)" in capsys.readouterr().out
    for name in ("metrics.json", "patch.npy", "patch.png", "patch_print.png", "trajectories.png", "trajectories.npz",
                 "frames.png", "attack.gif"):
        assert (run / name).is_file() and (tmp_path / "config_run" / name).is_file(), name
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run / "tb"))
    events.Reload()
    assert [e.step for e in events.Scalars("attack/loss")] == [0, 1]  # the iterations, written by save
    assert [e.value for e in events.Scalars("attack/loss")] == pytest.approx(objects.state.losses)
    # its config cannot load the objects it was given: none to rebuild the attack from with others
    assert attack.cfg.policy.name == "custom" and attack.cfg.policy._target_ is None
    assert not (run / "config.yaml").exists() and (tmp_path / "config_run" / "config.yaml").is_file()
    assert json.loads((run / "metrics.json").read_text()) == json.loads(json.dumps(metrics))
    _, patch, _ = read_attack_run(tmp_path / "config_run")  # what task=robustness reads
    np.testing.assert_array_equal(patch, result.patch[0, 0].numpy())
    assert list(cwd.iterdir()) == []
    assert list((xdg / "advrl" / "scenarios").glob("*.npz")), "the scenario cached in the user's cache directory"


def test_the_constructor_refuses_what_is_not_an_attack_in_one_line():
    import advrl
    from advrl.attack.scenario import Scenario, Target
    from advrl.config.schema import ConfigError

    policy = torch.nn.Linear(1, 1)
    scn = Scenario(kind="straight", seed=2, T=3, start=2, start_actions=np.zeros((2, 3), np.float32),
                   phi=np.zeros((4, 2)), side=1, benign_poses=np.zeros((4, 3)),
                   benign_actions=np.zeros((3, 3), np.float32), in_view=np.zeros(4), heading_change=0.0)
    tgt = Target(frames=np.zeros((4, 96, 96), np.float32), pose=np.zeros(3), trajectory=np.zeros((4, 3)), steer=0.1,
                 off_road_at=2)
    cases = [
        (lambda: advrl.PhysicalPatchAttack({"attack": {"eps": 0.5}}), "PhysicalPatchAttack got a dict: it takes a Config"),
        (lambda: advrl.PhysicalPatchAttack.from_config({"attack": {}}), "from_config got a dict"),
        (lambda: advrl.PhysicalPatchAttack(policy), "the world model and the scenario are needed too"),
        (lambda: advrl.PhysicalPatchAttack(policy, object(), scn), "scenario: a Scenario, not the (Scenario, Target)"),
        (lambda: advrl.PhysicalPatchAttack(policy, object(), (scn, tgt), epsilon=0.5),
         "epsilon=0.5 is not a setting: allowed an attack.* key"),
        (lambda: advrl.PhysicalPatchAttack(policy, object(), (scn, tgt), eps=2.0), "attack.eps=2.0 is out of range"),
        (lambda: advrl.PhysicalPatchAttack(policy, object(), (scn, tgt), eval={"margins": False}),
         "eval.margins is not a config key"),
        (lambda: advrl.PhysicalPatchAttack(policy, object(), (scn, tgt), T=10), "T=10 differs from the scenario's T=3"),
        (lambda: advrl.PhysicalPatchAttack(policy, object(), (scn, tgt), attack={"eot": {"samples": 2, "workers": 2}}),
         "attack.eot.workers=2: the simulator workers build the attack from its config"),
        (lambda: advrl.PhysicalPatchAttack(policy, object(), (scn, tgt)), "policy: a Linear, not a driving policy"),
    ]
    for build, words in cases:
        with pytest.raises(ConfigError) as e:
            build()
        assert words in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_another_configs_state_and_a_patch_that_cannot_lie_on_the_ground_are_refused(tmp_path, tiny_world):  # noqa: F811
    """generate(state=...) with a 10 x 10 state on a 25 x 30 attack, or one past its iterations;
    evaluate() on a NaN patch, one of another shape or beyond eps: one line each, no rollout."""
    import advrl
    from advrl.attack.optimise import AttackState
    from advrl.config.schema import ConfigError
    from advrl.envs.ground_patch import GroundPatchError

    cfg = advrl.compose(*_tiny(tiny_world, f"scenario.cache_dir={tmp_path / 'cache'}"))
    with advrl.PhysicalPatchAttack(cfg) as attack:
        small = torch.zeros(1, 1, 10, 10)
        with pytest.raises(ConfigError) as e:
            attack.generate(AttackState(iteration=1, patch=small, best_patch=small, best_loss=1.0, best_iteration=0),
                            progress=False)
        assert str(e.value) == ("generate(state=...): the state's patch has shape (1, 1, 10, 10), this attack's is "
                                "(1, 1, 25, 30) (attack.patch_hw=[25, 30]): the state of another config")
        late = attack.fresh_state()
        late.iteration = 7
        with pytest.raises(ConfigError, match=r"at iteration 7, past attack.iterations=2"):
            attack.generate(late, progress=False)
        nan = torch.full((1, 1, 25, 30), float("nan"))
        for patch, words in [(nan, "patch holds 750 values that are not finite"),
                             (torch.zeros(1, 1, 10, 10), "patch has shape (1, 1, 10, 10): this attack's is (1, 1, 25, "
                                                         "30)"),
                             (torch.ones(25, 30), "patch reaches 1, beyond attack.eps=0.9"),
                             ([[0.0]], "patch: a list, not a tensor or array")]:
            with pytest.raises(GroundPatchError) as e:
                attack.evaluate(patch)
            assert words in str(e.value) and "\n" not in str(e.value), str(e.value)
        assert attack.evaluate(np.zeros((25, 30), np.float32)).runs["attack"]["target_distance"] >= 0


NO_GUARD = '''
import advrl

cfg = advrl.compose({overrides})
with advrl.PhysicalPatchAttack(cfg) as attack:
    result = attack.generate(progress=False)
print("iterations run:", result.iterations_run)
'''


@pytest.mark.slow  # a script spawning two simulator workers: ~25 s
def test_a_script_without_a_main_guard_runs_the_eot_workers(tmp_path, tiny_world):  # noqa: F811
    """The simulator workers are spawned processes; they do not run the caller's script again, so
    a script needs no ``if __name__ == "__main__":`` guard for attack.eot.workers."""
    import os
    import subprocess
    import sys

    overrides = _tiny(tiny_world, f"scenario.cache_dir={tmp_path / 'cache'}", "attack.iterations=1",
                      "attack.select=loss", "attack.eot.samples=2", "attack.eot.starts=2", "attack.eot.workers=2")
    script = tmp_path / "attack_script.py"
    script.write_text(NO_GUARD.format(overrides=", ".join(repr(o) for o in overrides)))
    p = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                       env={**os.environ, "SDL_VIDEODRIVER": "dummy"})
    assert p.returncode == 0, p.stderr[-3000:]
    assert "iterations run: 1" in p.stdout
