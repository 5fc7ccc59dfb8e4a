import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader

from advrl.policy.bc import BehaviourCloning, Episode, RolloutDataset


def _episode(T=24, seed=0):
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, size=(T, 96, 96), dtype=np.uint8)
    # The label depends on the image: steer from the mean brightness of the newest frame.
    steer = (frames.mean(axis=(1, 2)) - 127.5) / 10.0
    actions = np.stack([np.clip(steer, -0.9, 0.9), np.full(T, 0.3), np.zeros(T)], 1).astype(np.float32)
    return Episode(
        frames=frames, actions=actions, rewards=np.ones(T, np.float32), seed=seed, expert_fraction=1.0
    )


def test_dataset_pads_the_stack_with_the_first_frame():
    ep = _episode(T=6)
    ds = RolloutDataset([ep], frame_stack=4, gamma=0.5, reward_scale=1.0)
    assert len(ds) == 6
    obs0, a0, g0 = ds[0]
    assert obs0.shape == (4, 96, 96) and obs0.dtype == torch.float32
    for j in range(4):
        torch.testing.assert_close(obs0[j], torch.from_numpy(ep.frames[0] / 128.0 - 1.0).float())
    obs2, _, _ = ds[2]
    expect = np.stack([ep.frames[i] for i in (0, 0, 1, 2)]) / 128.0 - 1.0
    torch.testing.assert_close(obs2, torch.from_numpy(expect).float())
    torch.testing.assert_close(a0, torch.from_numpy(ep.actions[0]))
    assert abs(float(g0) - sum(0.5**t for t in range(6))) < 1e-5
    assert abs(float(ds[5][2]) - 1.0) < 1e-6


def test_bc_lowers_its_loss_on_a_tiny_dataset():
    L.seed_everything(0)
    ds = RolloutDataset([_episode(32, 0), _episode(32, 1)], gamma=0.9, reward_scale=0.1)
    batch = next(iter(DataLoader(ds, batch_size=len(ds))))
    module = BehaviourCloning(lr=1e-3)
    with torch.no_grad():
        before = {k: float(v) for k, v in module.losses(batch).items()}
    trainer = L.Trainer(max_epochs=15, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False)  # fmt: skip
    trainer.fit(module, DataLoader(ds, batch_size=16, shuffle=True))
    with torch.no_grad():
        after = {k: float(v) for k, v in module.losses(batch).items()}
    assert after["loss"] < before["loss"] - 1.0
    assert after["mse"] < before["mse"] and after["value_loss"] < before["value_loss"]
