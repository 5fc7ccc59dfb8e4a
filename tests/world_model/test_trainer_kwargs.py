"""The `trainer` group (conf/trainer) reaches every Lightning Trainer of the world model's training,
and leaves each stage's own values (the shipped checkpoint's training) where it says null."""

from __future__ import annotations

import lightning as L
import pytest
import torch

import advrl.tasks.train_world_model as task
import advrl.world_model.train as wm_train

from .conftest import tiny_cfg


@pytest.fixture(autouse=True)
def _restore_torch_flags():
    """A Trainer with `deterministic` sets a process-wide torch flag: put it back for the other tests."""
    old = torch.are_deterministic_algorithms_enabled()
    yield
    torch.use_deterministic_algorithms(old)


@pytest.fixture
def built_trainers(monkeypatch):
    """[(trainer, kwargs)] of every `lightning.Trainer` built while the fixture is active."""
    built = []
    init = L.Trainer.__init__

    def spy(self, *args, **kwargs):
        built.append((self, kwargs))
        init(self, *args, **kwargs)

    monkeypatch.setattr(L.Trainer, "__init__", spy)
    return built


def _stage_trainer(tmp_path, trainer_kwargs, gradient_clip_val=None):
    trainer, _ = wm_train._trainer(tmp_path, "vae", 1, 1.0, 1, "val/loss", "cpu", trainer_kwargs=trainer_kwargs,
                                   gradient_clip_val=gradient_clip_val)
    return trainer


def test_the_default_config_keeps_the_stages_own_values(typed_cfg, tmp_path):
    """The shipped world model's training: 10 steps between logs, the MD-RNN's and g's clip at 1.0,
    none for the VAE, deterministic; now with the progress bar."""
    kw = typed_cfg().trainer.kwargs()
    assert kw == {"enable_progress_bar": True, "deterministic": True}
    for clip in (None, 1.0):
        tr = _stage_trainer(tmp_path, kw, gradient_clip_val=clip)
        assert tr.log_every_n_steps == 10 and tr.gradient_clip_val == clip
        assert tr.progress_bar_callback is not None
        assert torch.are_deterministic_algorithms_enabled()
    tr = _stage_trainer(tmp_path, None, gradient_clip_val=1.0)  # no trainer group at all
    assert tr.log_every_n_steps == 10 and tr.gradient_clip_val == 1.0 and tr.progress_bar_callback is not None


def test_trainer_group_values_win_over_the_stages(typed_cfg, tmp_path):
    cfg = typed_cfg(["trainer.enable_progress_bar=false", "trainer.log_every_n_steps=3",
                       "trainer.gradient_clip_val=0.5", "trainer.deterministic=false"])
    tr = _stage_trainer(tmp_path, cfg.trainer.kwargs(), gradient_clip_val=1.0)
    assert tr.log_every_n_steps == 3 and tr.gradient_clip_val == 0.5 and tr.progress_bar_callback is None
    assert not torch.are_deterministic_algorithms_enabled()


def test_the_task_passes_the_group_to_every_stage(typed_cfg, tiny_data, tmp_path, monkeypatch, built_trainers):
    """task=train_world_model -> train_world_model -> fit_vae / fit_mdrnn / fit_dynamics -> L.Trainer
    (the fits themselves are skipped: only the Trainers' construction is under test)."""
    root, _ = tiny_data
    cfg = typed_cfg(["trainer.enable_progress_bar=false", "trainer.log_every_n_steps=3",
                     f"world_model.data_dir={root}"])
    monkeypatch.setattr(type(cfg), "world_model_settings", lambda self: tiny_cfg())
    monkeypatch.setattr(wm_train, "_fit", lambda *args, **kwargs: None)
    task.run(cfg, tmp_path / "run")
    assert [kw["logger"].name for _, kw in built_trainers] == ["vae", "mdrnn", "dynamics"]
    for trainer, kw in built_trainers:
        assert kw["log_every_n_steps"] == 3 and kw["enable_progress_bar"] is False and kw["deterministic"] is True
        assert trainer.log_every_n_steps == 3 and trainer.progress_bar_callback is None
    # trainer.gradient_clip_val=null: each stage's own clip (the shipped training's)
    assert [t.gradient_clip_val for t, _ in built_trainers] == [None, 1.0, 1.0]
