"""Where a run's TensorBoard events go: ``<run_dir>/tb``, and in a sweep's job a run named by the
keys the sweep varies; the trainings' Lightning logger there.

Below the trainings (`advrl.policy.train`, `advrl.world_model.train`) and the attack's writer
(`advrl.eval.tensorboard`), which all log here.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

from advrl.io.atomic import ArtifactError
from advrl.io.hydra_sweep import sweep_grid


def sweep_run_name(hydra_cfg=None) -> str | None:
    """A sweep job's TensorBoard run name: its values of the keys the sweep varies (the command
    line's and the sweeper's params, `advrl.io.hydra_sweep.sweep_grid`), ``key=value`` sorted by key
    and joined by commas, e.g. ``attack.eps=0.3,scenario.seed=101``; every override of the job
    when the sweep varies none. None outside a sweep, or for a job without overrides.

    `hydra_cfg`: the job's Hydra config (default: Hydra's for this job, when there is one). A
    character that has no place in a directory name (``/`` of a path) becomes ``_``; a name over
    `MAX_NAME` characters is cut, with a hash of the whole so that it stays one job's."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if hydra_cfg is None:
        if not HydraConfig.initialized():
            return None
        hydra_cfg = HydraConfig.get()
    if hydra_cfg.mode != RunMode.MULTIRUN:
        return None
    overrides = {}
    for o in hydra_cfg.overrides.task:
        key, _, value = o.partition("=")
        overrides[key.lstrip("+~")] = value
    try:
        swept = sweep_grid(hydra_cfg.sweep.dir)
    except ArtifactError:  # the name only labels the run: an unreadable multirun.yaml must not fail the job
        swept = {}
    keys = [k for k in sorted(swept) if k in overrides] or sorted(overrides)
    if not keys:
        return None
    name = UNSAFE_IN_NAME.sub("_", ",".join(f"{k}={overrides[k]}" for k in keys))
    if len(name) > MAX_NAME:
        name = f"{name[:MAX_NAME - 9]}~{hashlib.sha256(name.encode()).hexdigest()[:8]}"
    return name


# What a run name keeps as it is (any other character becomes "_"), and its length: well within a
# file system's 255 bytes for a directory name, and readable in TensorBoard's run list.
UNSAFE_IN_NAME = re.compile(r"[^A-Za-z0-9._,=+\-@:\[\]]")
MAX_NAME = 160


def tensorboard_dir(run_dir, subdir: str = "tb") -> Path:
    """Where a run writes its TensorBoard events: ``<run_dir>/<subdir>``, and in a sweep's job
    ``<run_dir>/<subdir>/<sweep_run_name()>``, so that ``tensorboard --logdir <sweep dir>`` lists
    each job's run by its overrides (``0/tb/attack.eps=0.3``), not only by its number."""
    out = Path(run_dir) / subdir
    name = sweep_run_name()
    return out if name is None else out / name


def training_logger(run_dir, name: str, version: str = ""):
    """A training stage's Lightning TensorBoard logger under `tensorboard_dir(run_dir)`, without
    Lightning's default ``hp_metric`` (a -1 that nothing of these trainings updates)."""
    from lightning.pytorch.loggers import TensorBoardLogger

    return TensorBoardLogger(str(tensorboard_dir(run_dir)), name=name, version=version, default_hp_metric=False)
