"""Resume refuses a damaged Lightning checkpoint in one line naming it; checkpoints are written atomically."""

from __future__ import annotations

import errno
import os

import pytest
import torch

from advrl.io import ArtifactError
from advrl.io.checkpoint_io import AtomicCheckpointIO, check_resumable


def _truncated_checkpoint(path):
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = {"state_dict": {"w": torch.ones(1000)}, "loops": {}, "optimizer_states": []}
    torch.save(buf, path)
    path.write_bytes(path.read_bytes()[:300])  # what a copy killed half-way leaves


def test_check_resumable_names_a_truncated_or_foreign_file(tmp_path):
    bad = tmp_path / "last.ckpt"
    _truncated_checkpoint(bad)
    with pytest.raises(ArtifactError, match=r"last.ckpt: unreadable Lightning checkpoint .*delete it"):
        check_resumable(bad)
    torch.save({"w": torch.ones(2)}, bad)  # a weights-only file where the full state was expected
    with pytest.raises(ArtifactError, match=r"lacks \['state_dict', 'loops', 'optimizer_states'\]"):
        check_resumable(bad)


def test_world_model_resume_refuses_a_damaged_stage_checkpoint(tmp_path):
    from advrl.world_model.data import collect
    from advrl.world_model.train import train_world_model
    from tests.world_model.conftest import tiny_cfg

    cfg = tiny_cfg(collect={"rollouts": 2, "decisions": 12}, data={"val_fraction": 0.5})
    data = tmp_path / "data"
    collect(cfg, data, command="pytest", progress=False)
    out = tmp_path / "run"
    _truncated_checkpoint(out / "lightning" / "vae" / "last.ckpt")
    with pytest.raises(ArtifactError, match=str(out / "lightning" / "vae" / "last.ckpt")):
        train_world_model(cfg, data, out, resume=True)
    assert not (out / "stages").exists()  # refused before any stage was trained


def test_policy_resume_refuses_a_damaged_a2c_checkpoint(tmp_path):
    from advrl.policy.config import PolicyTrainConfig
    from advrl.policy.train import run_a2c

    last = tmp_path / "a2c_checkpoints" / "last.ckpt"
    _truncated_checkpoint(last)
    cfg = PolicyTrainConfig(bc=False, a2c_init="scratch", a2c_updates=1, a2c_vector="sync", renderer="fast")
    with pytest.raises(ArtifactError, match=str(last)):
        run_a2c(cfg, tmp_path, None, resume=True)


def test_a_lightning_checkpoint_on_a_full_disk_keeps_the_old_one(tmp_path, monkeypatch):
    from tests.reliability.test_disk_full import full_disk_fdopen

    io_ = AtomicCheckpointIO()
    path = tmp_path / "ckpts" / "last.ckpt"
    io_.save_checkpoint({"state_dict": {"w": torch.zeros(3)}, "global_step": 1}, path)
    monkeypatch.setattr(os, "fdopen", full_disk_fdopen(room=100))
    with pytest.raises(OSError) as e:
        io_.save_checkpoint({"state_dict": {"w": torch.ones(10_000)}, "global_step": 2}, path)
    monkeypatch.undo()
    assert e.value.errno == errno.ENOSPC
    assert io_.load_checkpoint(path, weights_only=True)["global_step"] == 1  # the old checkpoint, whole
    assert os.listdir(path.parent) == ["last.ckpt"]  # the temporary was in the same directory, and is gone


def test_world_model_killed_between_stages_resumes_to_the_uninterrupted_weights(tmp_path):
    """Killed after the VAE stage finished, before the MD-RNN saved an epoch: the resume reuses the
    VAE and its end-of-stage RNG state, so the MD-RNN (here sampling its latents: it uses the RNG)
    and g come out as in the uninterrupted run."""
    import shutil

    from advrl.world_model.data import collect
    from advrl.world_model.train import train_world_model
    from tests.world_model.conftest import tiny_cfg

    cfg = tiny_cfg(mdrnn={"latent_input": "sample", "max_epochs": 2}, vae={"max_epochs": 2})
    data = tmp_path / "data"
    collect(cfg, data, command="pytest", progress=False)
    full, killed = tmp_path / "full", tmp_path / "killed"
    train_world_model(cfg, data, full, evaluate=False)
    train_world_model(cfg, data, killed, evaluate=False)
    for p in ("stages/mdrnn.pt", "stages/mdrnn.rng.pt", "stages/dynamics.pt", "lightning/mdrnn", "lightning/dynamics",
              "world_model"):
        (shutil.rmtree if (killed / p).is_dir() else os.unlink)(killed / p)
    r = train_world_model(cfg, data, killed, resume=True, evaluate=False)
    assert "reused" in r["stages"]["vae"] and r["stages"]["mdrnn"]["resumed_from"] is None
    for name in ("vae", "mdrnn", "dynamics"):
        a = torch.load(full / "world_model" / f"{name}.pt", weights_only=True)
        b = torch.load(killed / "world_model" / f"{name}.pt", weights_only=True)
        assert all(torch.equal(a[k], b[k]) for k in a), name
