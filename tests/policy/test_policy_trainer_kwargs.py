"""The `trainer` group (conf/trainer) reaches the Lightning Trainers of the policy's BC rounds and
A2C, and leaves each stage's own values (the shipped policy's training) where it says null."""

from __future__ import annotations

import lightning as L
import numpy as np
import pytest
import torch

import advrl.policy.bc as bc
import advrl.policy.train as policy_train
import advrl.tasks.train_policy as task
from advrl.policy.config import PolicyTrainConfig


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


def _fake_rollouts(seeds, **kwargs):
    """Stands in for the expert's episodes (no env): 6 decisions of noise per seed."""
    rng = np.random.default_rng(seeds[0])
    return [bc.Episode(frames=rng.integers(0, 256, (6, 96, 96), dtype=np.uint8),
                       actions=rng.uniform([-1, 0, 0], [1, 1, 1], (6, 3)).astype(np.float32),
                       rewards=rng.normal(size=6).astype(np.float32), seed=s, expert_fraction=1.0)
            for s in seeds]  # fmt: skip


def test_stage_defaults_without_the_group(tmp_path):
    """trainer_kwargs=None: today's Trainers (BC logs every 10 steps, A2C every step, no clip)."""
    tr = policy_train._trainer(tmp_path, "bc_round0", "cpu", max_epochs=1)
    assert tr.log_every_n_steps == 10 and tr.gradient_clip_val is None
    tr = policy_train._trainer(tmp_path, "a2c", "cpu", log_every_n_steps=1, max_steps=1,
                               trainer_kwargs={"log_every_n_steps": None, "gradient_clip_val": None})
    assert tr.log_every_n_steps == 1


def test_the_task_passes_the_group_to_bc_and_a2c(typed_cfg, tmp_path, monkeypatch, built_trainers, caplog):
    """task=train_policy -> train_policy -> the BC rounds' and A2C's L.Trainer, fitted for real on
    tiny fake expert data and one A2C update (A2C keeps its own clip: the Trainer's is left out)."""
    cfg = typed_cfg(["trainer.enable_progress_bar=false", "trainer.log_every_n_steps=3",
                     "trainer.gradient_clip_val=0.5"])
    train_cfg = PolicyTrainConfig(
        expert_episodes=2, dagger_rounds=1, dagger_episodes=1, bc_epochs=1, dagger_epochs=1, bc_val_fraction=0.5,
        bc_round_eval_episodes=0, a2c_updates=1, a2c_num_envs=1, a2c_n_steps=4, a2c_value_warmup_updates=0,
        a2c_checkpoint_every=0, a2c_vector="sync", eval_episodes=0, workers=0,
    )  # fmt: skip
    cfg.policy.train = train_cfg
    monkeypatch.setattr(bc, "collect_rollouts", _fake_rollouts)
    with caplog.at_level("WARNING", logger="advrl.policy.train"):
        summary = task.run(cfg, tmp_path)
    assert summary["stages"]["a2c"]["updates"] == 1
    names = [kw["logger"][0].name for _, kw in built_trainers]
    assert names == ["bc_round0", "bc_round1", "a2c"]
    for trainer, kw in built_trainers:
        assert kw["enable_progress_bar"] is False and kw["deterministic"] is True
        assert trainer.log_every_n_steps == 3 and trainer.progress_bar_callback is None
    assert [t.gradient_clip_val for t, _ in built_trainers] == [0.5, 0.5, None]
    assert "trainer.gradient_clip_val=0.5 does not apply to A2C" in caplog.text


def test_the_default_config_keeps_the_stages_own_values(typed_cfg, tmp_path, monkeypatch, built_trainers):
    """The shipped policy's training: BC logs every 10 steps, A2C every step, no Trainer clip."""
    kw = typed_cfg().trainer.kwargs()
    assert kw == {"enable_progress_bar": True, "deterministic": True}
    calls = []

    def fit(self, *args, **kwargs):  # the Trainers' construction is under test, not their fits
        calls.append(self)

    monkeypatch.setattr(L.Trainer, "fit", fit)
    monkeypatch.setattr(bc, "collect_rollouts", _fake_rollouts)
    cfg = PolicyTrainConfig(expert_episodes=2, dagger_rounds=0, bc_epochs=1, bc_val_fraction=0.5,
                            bc_round_eval_episodes=0, a2c_updates=1, a2c_checkpoint_every=0, eval_episodes=0)
    policy_train.train_policy(cfg, tmp_path, trainer_kwargs=kw)
    assert len(calls) == 2
    (bc_tr, _), (a2c_tr, _) = built_trainers
    assert (bc_tr.log_every_n_steps, a2c_tr.log_every_n_steps) == (10, 1)
    assert bc_tr.gradient_clip_val is None and a2c_tr.gradient_clip_val is None
    assert bc_tr.progress_bar_callback is not None and a2c_tr.progress_bar_callback is not None
