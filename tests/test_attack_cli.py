"""The main job from the command line on a tiny setting: outputs, determinism, kill and resume.

Uses the shipped policy and a tiny world model made here (the shipped one's quality is not
what is tested); T=10, a handful of iterations.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from tests.conftest import REPO


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    from advrl.world_model.checkpoint import save_world_model
    from advrl.world_model.dynamics import CarDynamics
    from advrl.world_model.mdrnn import MDRNN
    from advrl.world_model.vae import VAE

    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("wm")
    save_world_model(out, VAE(latent=32, resolution=64, channels=(4, 8, 8, 8)),
                     MDRNN(latent=32, hidden=16, gaussians=2), CarDynamics(hidden=16, action_repeat=2),
                     frame_size=96, action_repeat=2, command="tests: tiny random world model")
    return out


# held-out conditions per tiny attack: the robust block's shape, not its 50 rollouts (tests/attack/test_eot.py)
ROBUST = 2


def attack_args(run_dir, world, cache, iterations=6, extra=()):
    return ["+experiment=straight", "attack.T=10", f"attack.iterations={iterations}", "attack.save_every=2",
            "attack.lr=0.05", "eval.random_patches=2", f"eval.robust.conditions={ROBUST}",
            f"world_model.checkpoint={world}",
            f"scenario.cache_dir={cache}", f"hydra.run.dir={run_dir}", *extra]


def run_cli(args, **kw):
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    return subprocess.run([sys.executable, "-m", "advrl.run", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=600, **kw)


def numbers(run_dir):
    m = json.loads((run_dir / "metrics.json").read_text())
    m.pop("timing")
    return m


def test_attack_writes_outputs_and_is_deterministic(tmp_path, tiny_world):
    cache = tmp_path / "cache"
    a, b = tmp_path / "a", tmp_path / "b"
    p = run_cli(attack_args(a, tiny_world, cache))
    assert p.returncode == 0, p.stderr[-3000:]
    for f in ("metrics.json", "patch.npy", "patch.png", "trajectories.png", "frames.png", "attack.gif",
              "attack_state.pt", "config.yaml", "run.json"):
        assert (a / f).is_file(), f
    m = numbers(a)
    assert m["scenario"] == "straight" and m["T"] == 10 and m["eps"] == 0.9 and m["iterations"] == 6
    for run in ("benign", "random", "attack"):
        assert run in m["runs"]
    assert m["runs"]["random"]["n"] == 2
    assert isinstance(m["runs"]["attack"]["success"], bool)
    # judged physically (the patch on the ground, gymnasium's renderer), the composite beside it
    assert m["eval_renderer"] == "gymnasium"
    for run in ("benign", "random", "attack"):
        assert run in m["runs_composite"]
    assert m["runs_composite"]["random"]["n"] == 2
    # the two evaluations differ in how the patch is drawn, not in the benign world's physics
    assert abs(m["runs"]["benign"]["target_distance"] - m["runs_composite"]["benign"]["target_distance"]) < 1.0
    mg = m["margin"]
    assert mg["n"] == 14 == len(mg["cases"]) and 0 <= mg["succeeded"] <= 14
    assert {c["case"] for c in mg["cases"]} >= {"along+0.1", "across-0.5", "gray_lighter2", "gray_darker2"}
    cf = m["composite_fidelity"]
    assert cf["pixels"] > 0 and cf["occluded_touched"] == 0 and cf["mean_abs_levels"] < 4.0
    rb = m["robust"]
    assert rb["n"] == ROBUST == len(rb["conditions"]) and rb["succeeded"] == sum(c["success"] for c in rb["conditions"])
    assert m["eot"]["samples"] == 1 and m["selection"]["validation"] is None
    out = p.stdout
    assert "margin:" in out and "small changes still succeed" in out
    assert "held-out conditions succeed" in out and "without the patch" in out
    assert rb["benign_succeeded"] == sum(c["benign_success"] for c in rb["conditions"])
    assert list(cache.glob("*.npz")), "the scenario is cached"
    # the same config and seed: the same numbers
    p = run_cli(attack_args(b, tiny_world, cache))
    assert p.returncode == 0, p.stderr[-3000:]
    assert numbers(b) == m


def test_attack_killed_and_resumed_matches_uninterrupted(tmp_path, tiny_world):
    cache = tmp_path / "cache"
    full, killed = tmp_path / "full", tmp_path / "killed"
    assert run_cli(attack_args(full, tiny_world, cache, iterations=8)).returncode == 0
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    proc = subprocess.Popen([sys.executable, "-m", "advrl.run", *attack_args(killed, tiny_world, cache, iterations=8,
                             extra=["attack.log_every=1"])], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    state = killed / "attack_state.pt"
    t0 = time.time()
    while not state.exists() and time.time() - t0 < 300 and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert state.exists(), "the attack should have saved a resumable state before the kill"
    assert not (killed / "metrics.json").exists()
    saved = torch.load(state, weights_only=True)
    assert 0 < saved["iteration"] < 8
    p = run_cli(attack_args(killed, tiny_world, cache, iterations=8))
    assert p.returncode == 0, p.stderr[-3000:]
    assert "resuming the attack at iteration" in p.stderr + p.stdout
    assert numbers(killed) == numbers(full)


@pytest.mark.parametrize("override, words", [
    ("attack.eps=0", ["attack.eps", "0 < eps <= 1"]),
    ("attack.eps=1.5", ["attack.eps", "1.5"]),
    ("attack.T=0", ["attack.T", "0"]),
    ("attack.patch_hw=[25,300]", ["attack.patch_hw", "300"]),
    ("scenario.kind=loop", ["scenario.kind", "loop"]),
    ("eval.renderer=opengl", ["eval.renderer", "opengl", "fast", "gymnasium"]),
])
def test_bad_attack_settings_are_named_before_optimising(tmp_path, tiny_world, override, words):
    p = run_cli(attack_args(tmp_path / "r", tiny_world, tmp_path / "cache", extra=[override]))
    assert p.returncode == 2
    line = p.stderr.strip().splitlines()[-1]
    for w in words:
        assert w in line, (w, line)
    assert not (tmp_path / "r" / "attack_state.pt").exists()


def test_missing_world_model_is_named(tmp_path):
    p = run_cli(attack_args(tmp_path / "r", tmp_path / "nowhere", tmp_path / "cache"))
    assert p.returncode == 2
    assert "nowhere" in p.stderr.strip().splitlines()[-1]


def test_a_seed_without_a_feasible_scenario_is_named_and_recorded(tmp_path, tiny_world):
    """The finder's refusal is one line, and the job leaves no_scenario.json (for the benchmark)."""
    run_dir = tmp_path / "r"
    p = run_cli(attack_args(run_dir, tiny_world, tmp_path / "cache",
                            extra=["scenario.kind=right", "scenario.seed=2", "scenario.max_decisions=45"]))
    assert p.returncode == 2, p.stderr[-2000:]
    line = p.stderr.strip().splitlines()[-1]
    assert "no feasible 'right' window" in line and "seed 2" in line, line
    rec = json.loads((run_dir / "no_scenario.json").read_text())
    assert rec["scenario"] == "right" and rec["seed"] == 2 and rec["T"] == 10 and "no feasible" in rec["reason"]
    assert not (run_dir / "metrics.json").exists()


def test_a_target_that_cannot_be_made_is_named_before_optimising(tmp_path, tiny_world):
    """T=4 decisions are too few for any scripted manoeuvre to leave the road: one line, no attack."""
    run_dir = tmp_path / "r"
    p = run_cli(attack_args(run_dir, tiny_world, tmp_path / "cache", extra=["attack.T=4"]))
    assert p.returncode == 2, p.stderr[-2000:]
    line = p.stderr.strip().splitlines()[-1]
    assert line.startswith("advrl: error: seed 2: no scripted manoeuvre leaves the road within T=4 decisions"), line
    assert json.loads((run_dir / "no_scenario.json").read_text())["T"] == 4
    assert not (run_dir / "attack_state.pt").exists() and not (run_dir / "metrics.json").exists()



@pytest.mark.slow  # a CLI EOT attack; tests/attack/test_eot.py tests its pass in the default run
def test_the_robust_patch_runs_and_is_chosen_on_its_validation_set(tmp_path, tiny_world):
    """attack.eot.samples=3 from the command line: K conditions per iteration, the validation set
    judged every attack.eot.validate_every iterations, the robust block; the same numbers twice."""
    cache = tmp_path / "cache"
    eot = ["attack.eot.samples=3", "attack.eot.starts=3", "attack.eot.validation=2", "attack.eot.validate_every=2"]
    a, b = tmp_path / "a", tmp_path / "b"
    p = run_cli(attack_args(a, tiny_world, cache, iterations=4, extra=eot))
    assert p.returncode == 0, p.stderr[-3000:]
    m = numbers(a)
    assert m["eot"] == {"samples": 3, "starts": 3}
    sel = m["selection"]
    assert sel["by"] == "physical" and sel["every"] == 2 and sel["checks"] == 2 and sel["validation"] == 2
    assert sel["judged_success"] in (0.0, 0.5, 1.0, True, False), "a share of the 2 validation conditions"
    assert m["robust"]["n"] == ROBUST
    p = run_cli(attack_args(b, tiny_world, cache, iterations=4, extra=eot))
    assert p.returncode == 0, p.stderr[-3000:]
    assert numbers(b) == m
