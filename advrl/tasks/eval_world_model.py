"""task=eval_world_model: fresh rollouts on `eval.seeds`, the world model's figures against its targets.

    python -m advrl.run task=eval_world_model eval.seeds=[30000,30001,30002]

Collects the rollouts into the run directory (as task=collect would, on those seeds only) and
writes world_model_eval.json: VAE MSE, MD-RNN NLL, one-step, open loop (k = 5, 10, 25), action
sensitivity and g's errors, each beside its baseline and target.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from omegaconf import DictConfig

from advrl.io import atomic_write_json
from advrl.tasks.world_model_common import world_model_config


def input_digests(cfg: DictConfig) -> dict:
    """What the result depends on besides the config: the world model (`checkpoint_digests`)."""
    from advrl.tasks.attack import world_model_dir
    from advrl.world_model.checkpoint import checkpoint_digests

    return {"world_model.checkpoint": checkpoint_digests(world_model_dir(cfg))}


def run(cfg: DictConfig, run_dir: Path) -> dict:
    from advrl.tasks.attack import world_model_dir
    from advrl.world_model.data import collect
    from advrl.world_model.train import evaluate_world_model

    wm = world_model_config(cfg)
    seeds = [int(s) for s in cfg.eval.seeds]
    wm = dataclasses.replace(wm, collect=dataclasses.replace(wm.collect, rollouts=0, extra_seeds=seeds))
    data = run_dir / "eval_rollouts"
    collect(wm, data, command="task=eval_world_model")
    out = evaluate_world_model(world_model_dir(cfg), data, seeds=seeds, cfg=wm)
    out = {"checkpoint": str(world_model_dir(cfg)), "seeds": seeds, **out}
    atomic_write_json(run_dir / "world_model_eval.json", out)
    passed = {k: v.get("pass") for k, v in out.get("targets", {}).items()}
    print(f"world model on {len(seeds)} fresh rollouts: {passed} -> {run_dir / 'world_model_eval.json'}")
    return out
