"""task=eval_world_model: fresh rollouts on `eval.seeds`, the world model's figures against its targets.

    python -m advrl.run task=eval_world_model eval.seeds=[30000,30001,30002]

Collects the rollouts into the run directory (as task=collect would, on those seeds only) and
writes world_model_eval.json: VAE MSE, MD-RNN NLL, one-step, open loop (k = 5, 10, 25), action
sensitivity and g's errors, each beside its baseline and target.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from advrl.config.schema import Config
from advrl.io import atomic_write_json

RESULT = ("world_model_eval.json", ("seeds", "targets"))


def input_digests(cfg: Config) -> dict:
    """What the result depends on besides the config: the world model (`checkpoint_digests`)."""
    from advrl.world_model.checkpoint import checkpoint_digests

    return {"world_model.checkpoint": checkpoint_digests(cfg.world_model.checkpoint_dir())}


def run(cfg: Config, run_dir: Path) -> dict:
    from advrl.world_model.data import collect
    from advrl.world_model.train import evaluate_world_model

    wm, where, seeds = cfg.world_model_settings(), cfg.world_model.checkpoint_dir(), list(cfg.eval.seeds)
    wm = dataclasses.replace(wm, collect=dataclasses.replace(wm.collect, rollouts=0, extra_seeds=seeds))
    data = run_dir / "eval_rollouts"
    collect(wm, data, command="task=eval_world_model")
    out = {"checkpoint": str(where), "seeds": seeds, **evaluate_world_model(where, data, seeds=seeds, cfg=wm)}
    atomic_write_json(run_dir / RESULT[0], out)
    passed = {k: v.get("pass") for k, v in out.get("targets", {}).items()}
    print(f"world model on {len(seeds)} fresh rollouts: {passed} -> {run_dir / RESULT[0]}")
    return out
