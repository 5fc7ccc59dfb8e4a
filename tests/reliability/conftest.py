"""Fixtures of the reliability tests: a tiny random world model (the attack's quality is not tested)."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="session")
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


def tiny_attack(world, cache, *extra):
    """A tiny attack job: T=10, 2 iterations, 1 random patch, no TensorBoard."""
    return ["+experiment=straight", "attack.T=10", "attack.iterations=2", "attack.save_every=2", "eval.robust.conditions=2",
            "eval.random_patches=1", "logger.tensorboard=false", f"world_model.checkpoint={world}",
            f"scenario.cache_dir={cache}", *extra]
