"""The Python API gives the CLI's numbers, and the README's example runs as written."""

from __future__ import annotations

import json
import re

import numpy as np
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
    """The README's Python block, with the overrides of a tiny run appended to its compose call."""
    text = (REPO / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "the README has no Python example"
    code = blocks[0]
    tiny = (f'"attack.T=10", "eval.random_patches=1", "world_model.checkpoint={tiny_world}", '
            f'"scenario.cache_dir={tmp_path / "cache"}", "attack.iterations=2"')
    code, n = re.subn(r'advrl\.compose\((.*?)\)', lambda m: f"advrl.compose({m.group(1)}, {tiny})", code, count=1)
    assert n == 1, "the example composes its config with advrl.compose(...)"
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert "metrics" in namespace and {"runs", "runs_composite", "margin"} <= set(namespace["metrics"])
