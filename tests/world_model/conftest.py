"""Tiny world-model data made once per test session: 3 short rollouts with a scripted actor."""

from __future__ import annotations

import pytest

from advrl.world_model.config import WorldModelConfig

TINY = {
    "resolution": 32,
    "latent": 8,
    "torch_threads": 1,
    "collect": {"rollouts": 3, "seed_start": 5, "decisions": 36, "burn_in": 3, "workers": 1, "policy": "weave",
                "tau_min": 0.1, "tau_max": 0.4},
    "vae": {"channels": [4, 8, 8, 16], "batch_size": 16, "max_epochs": 1},
    "mdrnn": {"hidden": 16, "gaussians": 3, "seq_len": 8, "seq_stride": 4, "batch_size": 8, "max_epochs": 1,
              "rollout_horizon": 3},
    "dynamics": {"hidden": 16, "horizon": 4, "batch_size": 32, "max_epochs": 1},
    "data": {"val_fraction": 0.34, "shard_cache": 2, "limit_val_batches": 2},
    "eval": {"context": 2, "horizons": [2, 4], "windows_per_rollout": 3, "sensitivity_k": 3,
             "steer_threshold": 0.0, "dynamics_horizon": 5},
}


def tiny_cfg(**over) -> WorldModelConfig:
    d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in TINY.items()}
    for k, v in over.items():
        if isinstance(v, dict):
            d.setdefault(k, {}).update(v)
        else:
            d[k] = v
    return WorldModelConfig.from_dict(d)


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    """(data_dir, manifest) of 3 rollouts x 36 decisions (seeds 5, 6, 7), collected in-process."""
    from advrl.world_model.data import collect

    out = tmp_path_factory.mktemp("wm_data")
    manifest = collect(tiny_cfg(), out, command="pytest tiny_data", progress=False)
    return out, manifest
