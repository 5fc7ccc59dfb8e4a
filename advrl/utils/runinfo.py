"""What every run records in its directory: resolved config, command and overrides, seeds, versions, git commit."""

from __future__ import annotations

import platform
import shlex
import socket
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from advrl.io import atomic_write_json, atomic_write_text

PACKAGES = ("advrl", "torch", "numpy", "gymnasium", "box2d", "pygame-ce", "kornia", "lightning",
            "hydra-core", "omegaconf", "tensorboard")
REPO_ROOT = Path(__file__).resolve().parents[2]
PROGRAM = "python -m advrl.run"


def git_commit(repo: Path = REPO_ROOT) -> dict:
    """{"commit": sha or "unknown", "dirty": bool or None} of the checkout advrl runs from."""
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=repo,
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
        return {"commit": sha, "dirty": bool(dirty)}
    except (OSError, subprocess.SubprocessError):
        return {"commit": "unknown", "dirty": None}


def package_versions() -> dict:
    out = {"python": sys.version.split()[0]}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def job_command() -> dict:
    """How this job was asked for, read from Hydra's config for the job (the same under every launcher:
    a Ray or joblib worker's own command line is not the job's).

    ``overrides``: the job's own (`hydra.overrides.task`: ``seed=1``, not the sweep's ``seed=0,1``);
    ``hydra_overrides``: `hydra.overrides.hydra` (``hydra/launcher=...``, ``hydra.sweep.dir=...``);
    ``command``: ``python -m advrl.run`` with the overrides, the command that runs this job by itself
    (a single run's hydra overrides included, as typed; a sweep job's are only in ``hydra_overrides``);
    ``mode`` (run | multirun) and, for a sweep's job, ``launcher`` (its class) and ``job_num``.
    Outside a Hydra job: this process's command line only.
    """
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized():
        return {"command": " ".join([Path(sys.argv[0]).name if sys.argv else "advrl.run", *sys.argv[1:]])}
    hydra = HydraConfig.get()
    task, hydra_overrides = list(hydra.overrides.task), list(hydra.overrides.hydra)
    multirun = hydra.mode == RunMode.MULTIRUN
    typed = [o for o in hydra_overrides if not o.startswith("hydra.mode=")]  # Hydra adds hydra.mode itself
    words = task if multirun else [*typed, *task]
    out = {"command": " ".join([PROGRAM, *map(shlex.quote, words)]), "overrides": task,
           "hydra_overrides": hydra_overrides, "mode": "multirun" if multirun else "run"}
    if multirun:
        out.update(launcher=str(hydra.launcher.get("_target_")), job_num=OmegaConf.select(hydra, "job.num"))
    return out


def run_record(cfg: DictConfig, extra_seeds: dict | None = None) -> dict:
    import torch

    return {
        **job_command(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "seeds": {"seed": int(cfg.seed), **(extra_seeds or {})},
        "git": git_commit(),
        "versions": package_versions(),
        "torch": {"threads": torch.get_num_threads(), "cuda": torch.cuda.is_available()},
    }


def write_run_record(cfg: DictConfig, run_dir: Path, extra_seeds: dict | None = None) -> dict:
    """Write `config.yaml` (resolved) and `run.json` into `run_dir`; returns the record."""
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    record = run_record(cfg, extra_seeds)
    atomic_write_json(run_dir / "run.json", record)
    return record
