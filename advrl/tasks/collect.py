"""task=collect: world-model rollouts (a policy with Gaussian action noise) into `world_model.data_dir`.

    python -m advrl.run task=collect world_model.data_dir=data/world_model/v1

Shards (.npz, atomic) and a manifest with seeds, tau, counts and sha256 per shard.
"""

from __future__ import annotations

from pathlib import Path

from advrl.config.schema import Config


def run(cfg: Config, run_dir: Path) -> dict:
    from advrl.world_model.data import collect

    out = Path(cfg.world_model.data_dir)
    manifest = collect(cfg.world_model_settings(), out,
                       command=f"python -m advrl.run task=collect world_model.data_dir={out}")
    print(f"collected -> {out} ({len(manifest.get('shards', []))} shards)")
    return manifest
