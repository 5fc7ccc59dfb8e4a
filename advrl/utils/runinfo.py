"""What every run records in its directory: resolved config, command and overrides, seeds, versions, git commit."""

from __future__ import annotations

import os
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
from advrl.utils.install import checkout_root

PACKAGES = ("advrl", "torch", "numpy", "gymnasium", "box2d", "pygame-ce", "kornia", "lightning",
            "hydra-core", "omegaconf", "tensorboard")
PROGRAM = "python -m advrl.run"
# How the CLI was invoked (`advrl` or `python -m advrl.run`), set by `advrl.run.cli` for the job
# processes the launchers start: they inherit the environment, not the command line.
PROGRAM_ENV = "ADVRL_PROGRAM"
NOT_A_CHECKOUT = "not a git checkout"


def program_name(argv0: str) -> str:
    """The command a user typed to start the CLI, from its ``sys.argv[0]``: ``advrl`` (the console
    script) or ``python -m advrl.run`` (``argv0`` is then advrl/run.py)."""
    return PROGRAM if Path(argv0).name in ("run.py", "__main__.py", "-m", "-c", "") else Path(argv0).name


def _git(repo: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, timeout=10)


def git_commit(repo: Path | None = None) -> dict:
    """{"commit", "dirty", "checkout"} of the git checkout `repo` (None: the checkout advrl runs
    from, `advrl.utils.install.checkout_root`, whatever the working directory): its commit's sha and whether
    tracked files differ from it; ``not a git checkout`` (dirty None) for an installed wheel or a
    source tree outside git, never the commit of some repository the files happen to lie in (a
    venv inside another checkout); ``unknown`` when git cannot tell (not installed, or refusing
    the repository), with git's reason as ``"error"``."""
    repo = checkout_root() if repo is None else repo
    out = {"commit": NOT_A_CHECKOUT, "dirty": None, "checkout": None if repo is None else str(repo)}
    if repo is None:
        return out
    try:
        top = _git(repo, "rev-parse", "--show-toplevel")
        if top.returncode != 0 and "not a git repository" in top.stderr:
            return out
        if top.returncode == 0 and Path(top.stdout.strip()).resolve() != Path(repo).resolve():
            return out  # the checkout's files lie inside another repository, which is not advrl's
        sha, dirty = _git(repo, "rev-parse", "HEAD"), _git(repo, "status", "--porcelain", "--untracked-files=no")
        failed = next((p for p in (top, sha, dirty) if p.returncode != 0), None)
        if failed is not None:
            why = (failed.stderr.strip().splitlines() or [f"git exited with status {failed.returncode}"])[0]
            return {**out, "commit": "unknown", "error": why}
    except (OSError, subprocess.SubprocessError) as e:
        return {**out, "commit": "unknown", "error": str(e)}
    return {**out, "commit": sha.stdout.strip(), "dirty": bool(dirty.stdout.strip())}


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
    ``command``: the program as invoked (``advrl`` or ``python -m advrl.run``: $ADVRL_PROGRAM, which
    `advrl.run.cli` sets) with the overrides, the command that runs this job by itself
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
    program = os.environ.get(PROGRAM_ENV) or PROGRAM
    out = {"command": " ".join([program, *map(shlex.quote, words)]), "overrides": task,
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
