import json
import time

import pytest

from advrl.io import ArtifactError
from advrl.world_model.checkpoint import load_world_model
from advrl.world_model.train import evaluate_world_model, train_world_model

from .conftest import tiny_cfg


def test_train_and_evaluate_end_to_end(tiny_data, tmp_path):
    root, _ = tiny_data
    cfg = tiny_cfg()
    t0 = time.perf_counter()
    r = train_world_model(cfg, root, tmp_path / "run", command="pytest", limit_train_batches=3)
    assert time.perf_counter() - t0 < 60
    ckpt = tmp_path / "run" / "world_model"
    m = json.loads((ckpt / "manifest.json").read_text())
    assert m["frame_size"] == 96 and m["latent"] == 8 and m["resolution"] == 32 and m["action_repeat"] == 2
    assert m["data"]["held_out_seeds"] == [7]
    met = r["metrics"]
    for key in ("vae_mse", "mdrnn_nll", "one_step", "open_loop", "action_sensitivity", "dynamics", "targets"):
        assert key in met
    assert set(met["open_loop"]) == {"k2", "k4"}
    assert met["seeds"] == [7]
    # TensorBoard logs with images were written for each stage
    for stage in ("vae", "mdrnn", "dynamics"):
        assert list((tmp_path / "run" / "tb" / stage).rglob("events.out.tfevents.*"))
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ev = EventAccumulator(str(next((tmp_path / "run" / "tb" / "vae").rglob("events.out.tfevents.*")))).Reload()
    assert ev.Tags()["images"]
    wm, _ = load_world_model(ckpt, frame_size=96, latent=8, action_repeat=2)
    again = evaluate_world_model(ckpt, root, seeds=[7], cfg=cfg)
    assert again["vae_mse"] == pytest.approx(met["vae_mse"], rel=1e-5)
    # resume reuses the finished stages
    r2 = train_world_model(cfg, root, tmp_path / "run", resume=True, evaluate=False)
    assert "reused" in r2["stages"]["vae"] and r2["stages"]["encode"]["reused"]


def test_train_refuses_bad_data_before_training(tmp_path):
    with pytest.raises(ArtifactError):
        train_world_model(tiny_cfg(), tmp_path, tmp_path / "run")
    assert not (tmp_path / "run" / "tb").exists()
