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

from advrl.config.schema import Config


def run(cfg: Config, run_dir: Path) -> dict:
    from advrl.world_model.train import train_world_model

    data = cfg.world_model.data_dir
    out = train_world_model(cfg.world_model_settings(), Path(data), run_dir, resume=cfg.resume,
                            trainer_kwargs=cfg.trainer.kwargs(),
                            command=f"python -m advrl.run task=train_world_model world_model.data_dir={data}")
    print(f"world model -> {out['checkpoint']} ({out['seconds'] / 60:.1f} min)")
    return out
