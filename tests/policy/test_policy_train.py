import numpy as np
import pytest
import torch

from advrl.policy.networks import BetaActorCritic
from advrl.policy.train import command_for, evaluate_policy, make_eval_env


def test_float64_gray_env_differs_from_ours_by_rounding_only():
    a, b = make_eval_env(8, "gymnasium"), make_eval_env(8, "gymnasium", gray_dtype="float64")
    oa, _ = a.reset(seed=5)
    ob, _ = b.reset(seed=5)
    assert oa.shape == ob.shape == (4, 96, 96) and ob.dtype == np.float32
    assert np.abs(oa - ob).max() < 1e-6
    with pytest.raises(ValueError, match="allowed float32, float64"):
        make_eval_env(8, "gymnasium", gray_dtype="float16")


def test_evaluate_policy_runs_full_episodes():
    torch.manual_seed(0)
    res = evaluate_policy(BetaActorCritic(), [1], action_repeat=50, renderer="gymnasium")
    assert res["seeds"] == [1] and len(res["returns"]) == 1 and res["frames"] == [1000]
    assert np.isfinite(res["mean"]) and res["std"] == 0.0


def test_command_lists_the_overrides():
    from advrl.policy.config import PolicyTrainConfig

    assert command_for(PolicyTrainConfig()) == "python -m advrl.run task=train_policy"
    cmd = command_for(PolicyTrainConfig(a2c_updates=10, bc=False, a2c_init="scratch"))
    assert cmd.endswith("policy.train.bc=false policy.train.a2c_init=scratch policy.train.a2c_updates=10")


def test_yaml_matches_the_schema(compose_cfg):
    """conf/policy/a2c.yaml composed as the CLI does (interpolations resolved) gives the schema's
    defaults, which are the shipped policy's training config (trained with env.renderer=gymnasium)."""
    from dataclasses import asdict

    from omegaconf import OmegaConf

    from advrl.policy.config import PolicyConfig, PolicyTrainConfig

    cfg = compose_cfg(["env.renderer=gymnasium"])
    a2c = OmegaConf.to_container(cfg.policy, resolve=True)
    train = a2c.pop("train")
    a2c.pop("scenario_seeds")  # group keys (the scenario finder's defaults), not the network's
    a2c.pop("scenario_view_seconds")
    assert asdict(PolicyTrainConfig(**train)) == asdict(PolicyTrainConfig())
    PolicyConfig(**a2c)
    ppo = OmegaConf.to_container(compose_cfg(["policy=paper_ppo"]).policy, resolve=True)
    ppo.pop("train")
    ppo.pop("scenario_seeds")
    assert ppo.pop("scenario_view_seconds") == 1.0
    ppo = PolicyConfig(**ppo)
    assert ppo.name == "paper_ppo" and ppo.action_repeat == 8


@pytest.mark.slow
def test_paper_ppo_reproduces_the_readme(paper_ppo_path):
    """The official convention (float64 gray, torch at 2 threads) gives the README's numbers."""
    from advrl.policy.checkpoint import load_policy

    net = load_policy("paper_ppo", paper_ppo_path)
    res = evaluate_policy(net, range(7001, 7006), 8, "gymnasium", gray_dtype="float64", num_threads=2)
    np.testing.assert_allclose(res["returns"], [888.4, 661.9, 917.3, 889.4, 910.1], atol=0.1)


@pytest.mark.slow
def test_train_policy_end_to_end_tiny(tmp_path):
    import json

    from advrl.policy.checkpoint import load_policy
    from advrl.policy.config import PolicyTrainConfig
    from advrl.policy.train import train_policy

    cfg = PolicyTrainConfig(
        expert_episodes=2, dagger_rounds=1, dagger_episodes=1, bc_epochs=1, dagger_epochs=1, bc_val_fraction=0.5,
        bc_round_eval_episodes=0, a2c_updates=2, a2c_value_warmup_updates=1, a2c_checkpoint_every=1,
        a2c_vector="sync", eval_episodes=1,
    )  # fmt: skip
    summary = train_policy(cfg, tmp_path)
    manifest = json.loads((tmp_path / "policy_a2c.json").read_text())
    assert manifest["evaluation"]["seeds"] == [10_000] and len(manifest["sha256"]) == 64
    assert manifest["command"].startswith("python -m advrl.run task=train_policy policy.train.")
    assert summary["stages"]["a2c"]["updates"] == 2
    load_policy("a2c", tmp_path / "policy_a2c.pt", action_repeat=2, frame_stack=4)
    # Resume: the A2C stage continues from its last Lightning checkpoint, BC is not redone.
    cfg2 = PolicyTrainConfig(**{**cfg.to_dict(), "a2c_updates": 3})
    summary2 = train_policy(cfg2, tmp_path, resume=True)
    assert summary2["stages"]["bc"] == {"resumed_from": str(tmp_path / "bc_policy.pt")}
    assert summary2["stages"]["a2c"]["updates"] == 3
    assert (tmp_path / "csv" / "a2c" / "resume1").is_dir()
    assert (tmp_path / "a2c_episodes.csv").read_text().startswith("env_frames,episode_return\n")
