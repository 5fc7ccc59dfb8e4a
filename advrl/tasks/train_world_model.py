"""task=train_world_model: VAE, MD-RNN and g on `world_model.data_dir`; checkpoint into the run dir.

    python -m advrl.run task=train_world_model world_model.data_dir=data/world_model/v1

Resume an interrupted run with `hydra.run.dir=<that run> resume=true`: finished stages are reused,
an unfinished one continues from its last epoch's Lightning checkpoint (`ckpt_path`); the result
is the uninterrupted run's (tests/reliability/test_resume_training.py). The `trainer` group
(conf/trainer/default.yaml: progress bar, logging frequency, gradient clip, deterministic) goes to
every stage's Lightning Trainer; epochs and the device are `world_model.*`.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from advrl.tasks.world_model_common import world_model_config


def trainer_kwargs(cfg: DictConfig) -> dict:
    """The `trainer` group (conf/trainer): Lightning Trainer keywords shared by every stage."""
    from advrl.config.schema import TrainerConfig

    return TrainerConfig.from_dict(OmegaConf.to_container(cfg.trainer, resolve=True)).kwargs()


def run(cfg: DictConfig, run_dir: Path) -> dict:
    from advrl.world_model.train import train_world_model

    wm = world_model_config(cfg)
    out = train_world_model(wm, Path(cfg.world_model.data_dir), run_dir, resume=bool(cfg.resume),
                            trainer_kwargs=trainer_kwargs(cfg),
                            command=f"python -m advrl.run task=train_world_model "
                                    f"world_model.data_dir={cfg.world_model.data_dir}")
    print(f"world model -> {out['checkpoint']} ({out['seconds'] / 60:.1f} min)")
    return out
