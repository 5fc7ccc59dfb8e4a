"""The paper's own setting (+experiment=paper): its PPO at action repeat 1, T 25, with a world
model whose g steps one frame (world_model=paper_r1, advrl/assets/world_model_paper_r1), and a
true stack of the last 4 frames."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

import advrl
from advrl.attack.setup import load_world
from advrl.config.checks import ConfigError
from advrl.config.schema import ASSETS, EnvConfig
from advrl.io import read_json, sha256_file
from advrl.world_model.checkpoint import load_world_model, read_manifest
from advrl.world_model.config import WorldModelConfig
from advrl.world_model.dynamics import FPS, T
from advrl.world_model.predictor import WorldModel
from tests.world_model.conftest import tiny_cfg

R1 = ASSETS / "world_model_paper_r1"


def test_paper_experiment_composes_the_papers_setting():
    cfg = advrl.compose("+experiment=paper")
    assert cfg.task == "attack" and cfg.policy.name == "paper_ppo"
    assert cfg.env.action_repeat == 1 and cfg.env.frame_stack == 4
    a = cfg.attack
    assert (a.T, a.eps, a.iterations, a.mode, a.objective) == (25, 0.9, 1000, "closed_loop", "state")
    assert cfg.scenario.kind == "straight" and cfg.scenario.min_start == 60
    assert cfg.world_model.action_repeat == 1 and cfg.world_model.checkpoint_dir() == R1
    seeds = dict(cfg.policy.scenario_seeds)
    assert cfg.scenario.seed == seeds["straight"]
    for kind in ("left", "right"):
        other = advrl.compose("+experiment=paper", f"scenario.kind={kind}")
        assert other.scenario.kind == kind and other.scenario.seed == seeds[kind]
    # the command line still wins over the experiment's values
    assert advrl.compose("+experiment=paper", "scenario.seed=9").scenario.seed == 9


def test_paper_r1_world_model_steps_one_frame_at_repeat_1():
    cfg = advrl.compose("+experiment=paper")
    world = load_world(cfg, torch.device("cpu"))
    assert world.dynamics.action_repeat == 1 and world.mdrnn is None and world.resolution == 64
    state = torch.zeros(1, 8)
    state[0, 4] = 30.0  # vy: driving along +y
    nxt = world.dynamics.step(state, torch.tensor([[0.0, 0.5, 0.0]]))
    assert nxt[0, T].item() == pytest.approx(1.0 / FPS)  # one decision is one physics frame
    assert 0.3 < nxt[0, 1].item() < 0.9  # about 30 units/s for 1/50 s


def test_paper_r1_refusals_are_one_line():
    # the shipped repeat-2 world model cannot serve repeat 1 (a repeat-2 g cannot be halved)
    with pytest.raises(ConfigError, match=r"env\.action_repeat=1: .*trained at action repeat 2 and serves "
                                          r"multiples of it only") as e:
        load_world(advrl.compose("+experiment=paper", "world_model=default"), torch.device("cpu"))
    assert "\n" not in str(e.value)
    # paper_r1 was trained at 1: world_model.action_repeat must say so
    with pytest.raises(ConfigError, match=r"world_model\.action_repeat=2: .*trained at action repeat 1") as e:
        load_world(advrl.compose("+experiment=paper", "world_model.action_repeat=2", "env.action_repeat=2"),
                   torch.device("cpu"))
    assert "\n" not in str(e.value)
    # no MD-RNN: the frame objective and the unrolled model are refused by name
    for over in (["attack.objective=frame"], ["attack.mode=imagination", "attack.imagination=vae"]):
        with pytest.raises(ConfigError, match=rf"no MD-RNN .*{' with '.join(over).replace('.', '[.]')}") as e:
            load_world(advrl.compose("+experiment=paper", *over), torch.device("cpu"))
        assert "\n" not in str(e.value)
    # the unrolled model through the differentiable renderer needs g alone
    load_world(advrl.compose("+experiment=paper", "attack.mode=imagination"), torch.device("cpu"))
    # asset:<name> names only the shipped world models
    with pytest.raises(ConfigError, match=r"world_model\.checkpoint='asset:nope' is not a shipped world model: "
                                          r"allowed asset:world_model, asset:world_model_paper_r1, or a ") as e:
        load_world(advrl.compose("+experiment=paper", "world_model.checkpoint=asset:nope"), torch.device("cpu"))
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="is not a shipped world model's name"):
        advrl.compose("world_model.checkpoint=asset:../assets/world_model")
    assert advrl.compose("world_model.checkpoint=asset:world_model").world_model.checkpoint_dir() == ASSETS / "world_model"


def test_paper_r1_repeat_1_g_composes_to_repeat_2():
    world = load_world(advrl.compose("+experiment=paper", "env.action_repeat=2"), torch.device("cpu"))
    assert world.dynamics.action_repeat == 2
    nxt = world.dynamics.step(torch.zeros(1, 8), torch.zeros(1, 3))
    assert nxt[0, T].item() == pytest.approx(2.0 / FPS)


def test_true_frame_stack_at_repeat_1():
    """At repeat 1 the stack holds the last 4 frames, one physics frame apart, not 4 copies."""
    from advrl.envs.window import EpisodeWindow
    from advrl.envs.wrappers import make_agent_env

    env = make_agent_env(1, "fast")
    try:
        obs, _ = env.reset(seed=0)
        gas = np.array([0.0, 1.0, 0.0], dtype=np.float32)
        for _ in range(70):  # past the zoom-in: the car drives
            previous = obs
            obs, *_ = env.step(gas)
        assert np.array_equal(obs[:-1], previous[1:])  # the stack shifts by one frame a decision
        for i in range(4):
            for j in range(i + 1, 4):
                assert np.abs(obs[i] - obs[j]).mean() > 1e-3, (i, j)
    finally:
        env.close()
    window = EpisodeWindow(0, np.tile([0.0, 1.0, 0.0], (70, 1)), EnvConfig(action_repeat=1))
    try:
        stack, poses = window.reset()
        assert np.allclose(np.diff(poses[:, 3]), 1.0 / FPS)  # the stacked frames' times: one frame apart
        assert np.all(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1) > 0.05)  # the car moved
        assert all(np.abs(stack[i] - stack[i + 1]).mean() > 1e-3 for i in range(3))
    finally:
        window.close()


def test_paper_r1_manifest_records_how_it_was_made_and_its_errors():
    m = read_manifest(R1, frame_size=96, latent=32, action_repeat=1, resolution=64)
    assert set(m["files"]) == {"vae", "dynamics"} and m["files"]["dynamics"]["config"]["action_repeat"] == 1
    for entry in m["files"].values():
        assert sha256_file(R1 / entry["file"]) == entry["sha256"]
    shipped = read_json(ASSETS / "world_model" / "manifest.json")
    assert m["files"]["vae"]["sha256"] == shipped["files"]["vae"]["sha256"]  # the shipped VAE
    assert m["vae_from"]["action_repeat"] == 2
    assert m["command"].startswith("python -m advrl.experiments.train_g")
    assert m["data"]["policy"] == "paper_ppo" and m["data"]["collect"]["action_repeat"] == 1
    held_out = m["validation"]["seeds"]
    assert held_out == shipped["validation"]["seeds"] == m["data"]["held_out_seeds"]
    g = m["validation"]["dynamics_horizons"]
    for key, seconds in (("k25", 0.5), ("k50", 1.0)):
        assert g[key]["seconds"] == seconds and g[key]["windows"] > 500
        for figure in ("median_position_error", "p90_position_error", "median_heading_error_deg"):
            assert math.isfinite(g[key][figure]) and g[key][figure] > 0
    assert g["k25"]["median_position_error"] < g["k50"]["median_position_error"]
    assert m["validation"]["dynamics"]["horizon"] == 25
    # the repo's shipped checkpoints stay small
    assert sum(p.stat().st_size for p in ASSETS.rglob("*") if p.is_file()) <= 40e6


def test_world_model_without_mdrnn_refuses_frames():
    wm, _ = load_world_model(R1, frame_size=96, latent=32, action_repeat=1, resolution=64)
    assert isinstance(wm, WorldModel) and wm.mdrnn is None
    with pytest.raises(ValueError, match="no MD-RNN"):
        wm.step_latent(torch.zeros(1, 32), None, torch.zeros(1, 3))
    with pytest.raises(ValueError, match="no MD-RNN"):
        wm.teacher_forced_frames(torch.zeros(2, 96, 96), torch.zeros(2, 3))
    assert wm.to_model(torch.zeros(2, 96, 96)).shape == (2, 64, 64)


def test_train_dynamics_alone(tiny_data, tmp_path):
    """g alone with another checkpoint's VAE: a loadable world model without MD-RNN, and its
    held-out errors are `evaluate_world_model`'s g figures."""
    from advrl.world_model.train import (
        evaluate_dynamics,
        evaluate_world_model,
        train_dynamics,
        train_world_model,
    )

    data, _ = tiny_data
    cfg = tiny_cfg()
    full = train_world_model(cfg, data, tmp_path / "full", max_steps=2, enable_progress_bar=False)
    out = train_dynamics(cfg, data, tmp_path / "g", Path(full["checkpoint"]), horizons=[3, 5], max_steps=3,
                         enable_progress_bar=False)
    ckpt = Path(out["checkpoint"])
    wm, m = load_world_model(ckpt, frame_size=96, latent=cfg.latent, action_repeat=2, resolution=cfg.resolution)
    assert wm.mdrnn is None and wm.dynamics is not None and set(m["files"]) == {"vae", "dynamics"}
    g = m["validation"]["dynamics_horizons"]
    assert set(g) >= {"k3", "k5"} and g["k3"]["seconds"] == pytest.approx(3 * 2 / 50)
    assert m["validation"]["dynamics"]["horizon"] == cfg.eval.dynamics_horizon == 5
    # the same figures as the full evaluation's g block, for the same g on the same tracks
    frames_model, _ = load_world_model(Path(full["checkpoint"]))
    both = WorldModel(frames_model.vae, frames_model.mdrnn, wm.dynamics)
    seeds = m["validation"]["seeds"]
    ref = evaluate_world_model(both, data, seeds=seeds, cfg=cfg)["dynamics"]
    again = evaluate_dynamics(wm.dynamics, data, seeds, [5])["k5"]
    for key in ("windows", "median_position_error", "p90_position_error", "median_heading_error_deg"):
        assert again[key] == pytest.approx(ref[key]) == pytest.approx(m["validation"]["dynamics"][key])


def test_train_g_script_refuses_bad_config_in_one_line(tmp_path, capsys):
    from advrl.experiments.train_g import main

    assert main(["--out", str(tmp_path), "world_model.action_repeat=3"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("train_g: error: world_model.action_repeat=3 differs from") and "\n" not in err


def test_paper_r1_config_collects_what_the_manifest_records():
    cfg = advrl.compose("policy=paper_ppo", "env.action_repeat=1", "world_model=paper_r1")
    wm = cfg.world_model_settings()
    m = read_manifest(R1)
    assert wm.to_dict()["collect"] == m["data"]["collect"]["collect"]
    assert wm.to_dict()["dynamics"] == m["config"]["dynamics"]
    assert isinstance(WorldModelConfig.from_dict(m["config"]), WorldModelConfig)
