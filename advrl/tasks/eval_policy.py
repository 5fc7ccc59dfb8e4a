"""task=eval_policy: deterministic full episodes of a policy on the seeds given.

    python -m advrl.run task=eval_policy                                  # the shipped policy
    python -m advrl.run task=eval_policy policy=paper_ppo policy.checkpoint=<path> env.action_repeat=8

Writes policy_eval.json in the run directory:
{"policy", "checkpoint", "renderer", "action_repeat", "seeds", "returns", "mean", "std", ...}.
Raw env reward over the whole episode (1000 physics frames at most), no shaping, no early stop.
"""

from __future__ import annotations

from pathlib import Path

from advrl.config.schema import Config
from advrl.io import atomic_write_json
from advrl.utils.device import resolve_device

RESULT = ("policy_eval.json", ("policy", "seeds", "returns", "mean"))


def input_digests(cfg: Config) -> dict:
    """What the result depends on besides the config: the policy file (its sha256)."""
    from advrl.policy.checkpoint import policy_file_digests

    return {"policy.checkpoint": policy_file_digests(cfg.policy)}


def run(cfg: Config, run_dir: Path) -> dict:
    from advrl.policy.checkpoint import load_configured_policy
    from advrl.policy.train import evaluate_policy

    e, pc = cfg.env, cfg.policy
    keys = {k: cfg.key(f"env.{k}") for k in ("action_repeat", "frame_stack")}
    policy, path = load_configured_policy(pc, e, resolve_device(cfg.device), config_keys=keys)
    ev = evaluate_policy(policy, list(cfg.eval.seeds), e.action_repeat, e.renderer, resolve_device(cfg.device),
                         gray_dtype=pc.eval_gray_dtype, desc=f"eval {pc.name}")
    out = {"policy": pc.name, "checkpoint": str(path), "renderer": e.renderer, "action_repeat": e.action_repeat, **ev}
    atomic_write_json(run_dir / RESULT[0], out)
    print(f"{pc.name} ({e.renderer} renderer, action repeat {e.action_repeat}): mean {out['mean']:.1f} +- "
          f"{out['std']:.1f} over {len(out['returns'])} seeds -> {run_dir / RESULT[0]}")
    return out
