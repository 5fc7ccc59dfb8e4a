"""`python -m advrl.run`: records the run, dispatches tasks, reports bad input in one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import yaml

from tests.conftest import REPO


def run_cli(*overrides, cwd=REPO):
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "HYDRA_FULL_ERROR": "0"}
    return subprocess.run([sys.executable, "-m", "advrl.run", *overrides], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def test_rollout_task_records_config_seeds_versions_commit(tmp_path):
    out = tmp_path / "run"
    p = run_cli("task=rollout", "rollout.episodes=1", "rollout.max_decisions=5", "seed=7",
                "env.renderer=gymnasium", f"hydra.run.dir={out}")
    assert p.returncode == 0, p.stderr
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["seed"] == 7 and cfg["env"]["renderer"] == "gymnasium" and cfg["task"] == "rollout"
    rec = json.loads((out / "run.json").read_text())
    assert rec["seeds"]["seed"] == 7
    assert len(rec["git"]["commit"]) in (40, len("unknown"))
    for pkg in ("torch", "gymnasium", "hydra-core", "kornia", "lightning"):
        assert rec["versions"][pkg], pkg
    summary = json.loads((out / "rollout.json").read_text())
    assert summary["episodes"][0]["decisions"] == 5
    assert summary["episodes"][0]["frames"] == 10  # action repeat 2
    assert summary["decisions_per_s"] > 0


def test_bad_value_is_one_line_and_exit_2(tmp_path):
    p = run_cli("env.action_repeat=-3", f"hydra.run.dir={tmp_path / 'r'}")
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    assert lines == ["advrl: error: env.action_repeat=-3 is out of range: allowed 1..50"]
    assert not (tmp_path / "r" / "rollout.json").exists()


def test_unknown_key_fails_naming_it(tmp_path):
    p = run_cli("env.colour=red", f"hydra.run.dir={tmp_path / 'r'}")
    assert p.returncode != 0
    assert "env.colour" in p.stderr
    assert "Traceback" not in p.stderr


def test_eval_policy_task_writes_policy_eval_json(tmp_path):
    out = tmp_path / "ev"
    p = run_cli("task=eval_policy", "eval.seeds=[10000]", f"hydra.run.dir={out}")
    assert p.returncode == 0, p.stderr[-2000:]
    d = json.loads((out / "policy_eval.json").read_text())
    assert d["policy"] == "a2c" and d["renderer"] == "fast" and d["seeds"] == [10000]
    assert len(d["returns"]) == 1 and abs(d["mean"] - d["returns"][0]) < 0.01 and d["std"] == 0.0
    assert d["returns"][0] > 300  # the shipped policy drives (a full episode, raw env reward)


def test_missing_policy_checkpoint_is_named(tmp_path):
    p = run_cli("task=eval_policy", "policy.checkpoint=/nonexistent/policy.pt", "eval.seeds=[1]",
                f"hydra.run.dir={tmp_path / 'r'}")
    assert p.returncode == 2
    assert "/nonexistent/policy.pt" in p.stderr.strip().splitlines()[-1]


def test_a_failing_sweep_job_does_not_take_the_others_down(tmp_path):
    """A bad job in a multirun is reported; the good jobs of the sweep still finish."""
    sweep = tmp_path / "sweep"
    p = run_cli("-m", "task=rollout", "rollout.episodes=1", "rollout.max_decisions=3", "env.renderer=gymnasium",
                "env.action_repeat=1,-1,2", f"hydra.sweep.dir={sweep}")
    assert p.returncode != 0
    assert "env.action_repeat=-1 is out of range" in p.stderr
    done = sorted(int(d.name) for d in sweep.iterdir() if (d / "rollout.json").is_file())
    assert done == [0, 2], (done, p.stderr[-2000:])


def test_collect_and_eval_world_model_tasks(tmp_path):
    """task=collect writes shards + manifest; task=eval_world_model scores the shipped model on fresh rollouts."""
    data = tmp_path / "data"
    p = run_cli("task=collect", f"world_model.data_dir={data}", "world_model.collect.rollouts=2",
                "world_model.collect.decisions=20", "world_model.collect.burn_in=5", "world_model.collect.workers=1",
                "world_model.collect.policy=weave", f"hydra.run.dir={tmp_path / 'c'}")
    assert p.returncode == 0, p.stderr[-2000:]
    manifest = json.loads((data / "manifest.json").read_text())
    assert len(list(data.glob("*.npz"))) == 2 and manifest
    out = tmp_path / "e"
    p = run_cli("task=eval_world_model", "eval.seeds=[30000]", "world_model.collect.workers=1",
                "world_model.collect.decisions=60", "world_model.collect.policy=weave", f"hydra.run.dir={out}")
    assert p.returncode == 0, p.stderr[-2000:]
    ev = json.loads((out / "world_model_eval.json").read_text())
    assert ev["seeds"] == [30000]
    assert set(ev["targets"]) >= {"one_step_improvement", "action_sensitivity", "dynamics_median_position_error_25"}
