import math

import lightning as L
import pytest
import torch

from advrl.policy.a2c import A2C


def _module(**kw):
    return A2C(num_envs=2, n_steps=16, vector="sync", no_progress_patience=4, seed=3, **kw)


def _trainer(max_steps, **kw):
    return L.Trainer(max_steps=max_steps, accelerator="cpu", logger=False, enable_progress_bar=False,
                     enable_model_summary=False, **kw)  # fmt: skip


def test_a2c_updates_are_finite_and_change_the_parameters():
    torch.manual_seed(0)
    m = _module(lr=1e-3)
    before = {k: v.clone() for k, v in m.net.state_dict().items()}
    tr = _trainer(2, enable_checkpointing=False)
    tr.fit(m)
    assert tr.global_step == 2
    for key in ("train/loss", "train/policy_loss", "train/value_loss", "train/entropy"):
        assert math.isfinite(float(tr.callback_metrics[key])), key
    assert int(m.env_frames) == 2 * 16 * 2 * 2  # updates * steps * envs * action repeat
    assert any(not torch.equal(before[k], v) for k, v in m.net.state_dict().items())
    assert m.envs is None  # closed at the end of fit


def test_gae_matches_a_hand_computation():
    m = _module(gamma=0.5, gae_lambda=1.0)
    rewards = torch.tensor([[1.0], [1.0], [1.0]])
    values = torch.zeros(3, 1)
    dones = torch.tensor([[0.0], [1.0], [0.0]])
    adv, ret = m.gae(rewards, values, dones, last_value=torch.tensor([4.0]))
    # step 1 ends its episode; step 2 bootstraps from the last value: 1 + 0.5 * 4 = 3
    torch.testing.assert_close(ret.squeeze(1), torch.tensor([1.5, 1.0, 3.0]))
    torch.testing.assert_close(adv, ret)


def test_value_warmup_leaves_the_actor_alone():
    m = _module(value_warmup_updates=5, lr=1e-3)
    actor = {
        k: v.clone()
        for k, v in m.net.state_dict().items()
        if k.startswith(("alpha_head", "beta_head", "fc."))
    }
    _trainer(1, enable_checkpointing=False).fit(m)
    for k, v in actor.items():
        assert torch.equal(m.net.state_dict()[k], v), k


def test_resume_from_a_lightning_checkpoint(tmp_path):
    from lightning.pytorch.callbacks import ModelCheckpoint

    m = _module()
    cb = ModelCheckpoint(dirpath=tmp_path, every_n_train_steps=2, save_last=True)
    _trainer(2, callbacks=[cb]).fit(m)
    last = tmp_path / "last.ckpt"
    assert last.exists()
    saved = {k: v.clone() for k, v in m.net.state_dict().items()}

    m2 = _module()
    assert any(not torch.equal(saved[k], v) for k, v in m2.net.state_dict().items())
    tr = _trainer(3, enable_checkpointing=False)
    tr.fit(m2, ckpt_path=str(last))
    assert tr.global_step == 3  # 2 restored + 1 new
    assert int(m2.resumes) == 1
    assert int(m2.env_frames) == 3 * 16 * 2 * 2  # the counter carried over
    assert any(not torch.equal(saved[k], v) for k, v in m2.net.state_dict().items())


def test_unknown_optimizer_is_refused():
    with pytest.raises(ValueError, match="allowed adam, rmsprop"):
        _module(optimizer="sgd").configure_optimizers()


def test_episode_returns_reach_the_loggers(tmp_path):
    from lightning.pytorch.loggers import CSVLogger

    m = _module()
    m.hparams.no_progress_patience = 1  # every decision without a new tile ends the episode
    logger = CSVLogger(str(tmp_path), name="a2c", version="")
    L.Trainer(max_steps=1, accelerator="cpu", logger=logger, log_every_n_steps=1, enable_progress_bar=False,
              enable_model_summary=False, enable_checkpointing=False).fit(m)  # fmt: skip
    assert m.episode_returns  # (env frames, return) of the short episodes
    text = (tmp_path / "a2c" / "metrics.csv").read_text()
    assert "episode/return" in text.splitlines()[0] and "train/policy_loss" in text
