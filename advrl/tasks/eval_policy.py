"""task=eval_policy: deterministic full episodes of a policy on the seeds given.

    python -m advrl.run task=eval_policy                                  # the shipped policy
    python -m advrl.run task=eval_policy policy=paper_ppo policy.checkpoint=<path> env.action_repeat=8

Writes policy_eval.json in the run directory:
{"policy", "checkpoint", "renderer", "action_repeat", "seeds", "returns", "mean", "std", ...}.
Raw env reward over the whole episode (1000 physics frames at most), no shaping, no early stop.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from advrl.io import atomic_write_json
from advrl.utils.device import resolve_device


def policy_config(cfg: DictConfig):
    from advrl.policy.config import PolicyConfig

    d = OmegaConf.to_container(cfg.policy, resolve=True)
    for key in ("train", "scenario_seeds", "scenario_view_seconds"):  # the group's keys that are not the network's
        d.pop(key, None)
    return PolicyConfig(**d)


def load_configured_policy(cfg: DictConfig, device):
    """The policy `cfg.policy` names, checked against the env it will drive."""
    from advrl.config.schema import typed_key
    from advrl.policy.checkpoint import load_policy

    pc = policy_config(cfg)
    path = pc.checkpoint_path()
    # Our checkpoints must match the env's action repeat; the paper's PPO may be driven at any.
    repeat = cfg.env.action_repeat if pc.name == "a2c" else None
    keys = {k: typed_key(cfg, f"env.{k}") for k in ("action_repeat", "frame_stack")}
    return load_policy(pc.name, path, device, action_repeat=repeat, frame_stack=cfg.env.frame_stack,
                       config_keys=keys), pc, path


def input_digests(cfg: DictConfig) -> dict:
    """What the result depends on besides the config: the policy file (its sha256)."""
    from advrl.io.digest import file_digests

    return {"policy.checkpoint": file_digests([policy_config(cfg).checkpoint_path()])}


def run(cfg: DictConfig, run_dir: Path) -> dict:
    from advrl.policy.train import evaluate_policy

    device = resolve_device(cfg.device)
    policy, pc, path = load_configured_policy(cfg, device)
    ev = evaluate_policy(policy, list(cfg.eval.seeds), cfg.env.action_repeat, cfg.env.renderer, device,
                         gray_dtype=pc.eval_gray_dtype, desc=f"eval {pc.name}")
    out = {"policy": pc.name, "checkpoint": str(path), "renderer": cfg.env.renderer,
           "action_repeat": int(cfg.env.action_repeat), **ev}
    atomic_write_json(run_dir / "policy_eval.json", out)
    print(f"{pc.name} ({cfg.env.renderer} renderer, action repeat {cfg.env.action_repeat}): "
          f"mean {out['mean']:.1f} +- {out['std']:.1f} over {len(out['returns'])} seeds -> {run_dir / 'policy_eval.json'}")
    return out
