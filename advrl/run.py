"""The one entry point: `python -m advrl.run [task=...] [overrides]`.

Builds the config with Hydra, validates it, records the run, dispatches on `cfg.task` to
`advrl.tasks.<task>.run(cfg, run_dir)`, and turns the project's known errors (bad config,
missing or corrupt files) into one line on stderr and exit status 2.
"""

from __future__ import annotations

import importlib
import logging
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from advrl.config.schema import ConfigError, register_configs, validate
from advrl.io import ArtifactError

log = logging.getLogger("advrl")
register_configs()

# Errors that mean "bad input", reported as one line, never a traceback.
USER_ERRORS: tuple[type[BaseException], ...] = (ConfigError, ArtifactError, FileNotFoundError)


def execute(cfg: DictConfig, run_dir: Path) -> dict:
    """Validate, record and run one task; returns the task's summary dict."""
    import lightning

    from advrl.utils.runinfo import write_run_record

    validate(cfg)
    if cfg.torch_threads:
        import torch

        torch.set_num_threads(int(cfg.torch_threads))
    lightning.seed_everything(int(cfg.seed), workers=True, verbose=False)
    write_run_record(cfg, run_dir)
    task = importlib.import_module(f"advrl.tasks.{cfg.task}")
    return task.run(cfg, run_dir)


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> dict | None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        return execute(cfg, run_dir)
    except USER_ERRORS as e:
        print(f"advrl: error: {e}", file=sys.stderr)
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            # A sweep job must not exit its launcher's worker process (that aborts the whole
            # sweep, running jobs included): Hydra records the job as failed, the others go on.
            raise
        sys.exit(2)


if __name__ == "__main__":
    main()
