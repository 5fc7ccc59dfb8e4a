"""The shipped world model (advrl/assets/world_model) loads, is small, and met its targets."""

from pathlib import Path

import pytest
import torch

from advrl.world_model.checkpoint import load_world_model

ASSET = Path(__file__).resolve().parents[2] / "advrl" / "assets" / "world_model"


@pytest.fixture
def shipped():
    if not (ASSET / "manifest.json").is_file():
        pytest.skip("no shipped world model")
    return load_world_model(ASSET, frame_size=96, latent=32, action_repeat=2, resolution=64)


def test_shipped_world_model(shipped):
    wm, m = shipped
    assert sum(p.stat().st_size for p in ASSET.iterdir()) < 30e6
    assert all(t["pass"] for t in m["validation"]["targets"].values()), m["validation"]["targets"]
    a = torch.zeros(2, 3, requires_grad=True)
    frame, z, h, s = wm.step(torch.zeros(2, 4, 96, 96), None, a, torch.zeros(2, 8))
    assert frame.shape == (2, 64, 64) and s.shape == (2, 8)
    frame.mean().backward()
    assert a.grad.abs().sum() > 0
