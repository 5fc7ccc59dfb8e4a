"""task=collect: world-model rollouts (a policy with Gaussian action noise) into `world_model.data_dir`.

    python -m advrl.run task=collect world_model.data_dir=data/world_model/v1

Shards (.npz, atomic) and a manifest with seeds, tau, counts and sha256 per shard.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from advrl.tasks.world_model_common import world_model_config


def run(cfg: DictConfig, run_dir: Path) -> dict:
    from advrl.world_model.data import collect

    wm = world_model_config(cfg)
    out = Path(cfg.world_model.data_dir)
    manifest = collect(wm, out, command=f"python -m advrl.run task=collect world_model.data_dir={out}")
    print(f"collected -> {out} ({len(manifest.get('shards', []))} shards)")
    return manifest
