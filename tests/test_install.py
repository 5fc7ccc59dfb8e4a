"""A normal install: the wheel, installed outside the checkout, carries its configs, assets and
experiment scripts, and runs the CLI and an attack from any directory."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.conftest import REPO


@pytest.mark.slow
def test_a_wheel_installed_outside_the_checkout_runs_an_attack(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path / "dist"), str(REPO)], check=True, capture_output=True)
    (wheel,) = (tmp_path / "dist").glob("advrl-*.whl")
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
                   check=True, capture_output=True)
    env = {**os.environ, "PYTHONPATH": str(site), "SDL_VIDEODRIVER": "dummy"}
    work = tmp_path / "elsewhere"
    work.mkdir()

    def run(*args, **kw):
        return subprocess.run([sys.executable, *args], cwd=work, env=env, capture_output=True, text=True,
                              timeout=900, **kw)

    where = run("-c", "import advrl, advrl.run; print(advrl.__file__); print(advrl.run.CONF_DIR)")
    assert where.returncode == 0, where.stderr[-2000:]
    assert all(line.startswith(str(site)) for line in where.stdout.split()), where.stdout  # not the checkout
    help_ = run("-m", "advrl.run", "--help")
    assert help_.returncode == 0 and "+experiment=straight" in help_.stdout, help_.stderr[-2000:]
    assert run("-m", "advrl.experiments.tables", "--help").returncode == 0
    attack = run("-m", "advrl.run", "+experiment=straight", "eval.robust.conditions=2", "attack.T=10", "attack.iterations=2",
                 "eval.random_patches=1", "hydra.run.dir=run", "scenario.cache_dir=cache")
    assert attack.returncode == 0, attack.stderr[-3000:]
    metrics = json.loads((work / "run" / "metrics.json").read_text())
    assert metrics["world_model"].startswith(str(site)) and metrics["policy_checkpoint"].startswith(str(site))
    assert metrics["runs"]["attack"]["target_distance"] >= 0
    # no checkout: run.json says so rather than some repository's commit; hints and paths fit a wheel
    record = json.loads((work / "run" / "run.json").read_text())
    assert record["git"] == {"commit": "not a git checkout", "dirty": None, "checkout": None}
    assert record["command"].startswith("python -m advrl.run ")
    hint = run("-c", "from advrl.utils.install import install_hint; print(install_hint('slurm'))")
    assert hint.stdout.strip() == "pip install 'advrl[slurm]'", hint.stderr[-2000:]
    env.pop("ADVRL_PAPER_PPO", None)
    ppo = run("-m", "advrl.run", "task=eval_policy", "policy=paper_ppo", "eval.seeds=[1]", "hydra.run.dir=ppo")
    line = ppo.stderr.strip().splitlines()[-1]
    assert ppo.returncode == 2 and f"beside the current directory {work}" in line and str(site) not in line, ppo.stderr
