"""The one entry point: `python -m advrl.run [task=...] [overrides]`.

Builds the config with Hydra, validates it, records the run, dispatches on `cfg.task` to
`advrl.tasks.<task>.run(cfg, run_dir)`, and turns the project's known errors (bad config,
missing or corrupt files, a full disk) into one line on stderr and exit status 2.

Finished jobs are not redone: a task with one result file (`RESULTS`: the attack's metrics.json,
...) that returns leaves ``finished.json`` beside it (the result's sha256 and the digest of the
resolved config). Started again in the same directory (a re-run sweep, `hydra.run.dir=...`) with
`skip_finished=true` (the default), the job logs ``already finished: <result>`` and returns the
stored result without recomputing when that record, the config digest, the result's sha256 and
its required keys all check out; anything else (no record, another config, a truncated or
changed result) is redone.
"""

from __future__ import annotations

import errno
import hashlib
import importlib
import json
import logging
import sys
import time
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from advrl.config.schema import ConfigError, register_configs, validate
from advrl.eval.sweep import REQUIRED_KEYS as ATTACK_KEYS
from advrl.io import ArtifactError, atomic_write_json, sha256_file

log = logging.getLogger("advrl")
register_configs()

# Errors that mean "bad input", reported as one line, never a traceback.
USER_ERRORS: tuple[type[BaseException], ...] = (ConfigError, ArtifactError, FileNotFoundError)
# OSErrors that mean the disk (or the quota) is full: also one line (atomic writes kept the old files).
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)

# Tasks whose run ends with one JSON result: (file in the run directory, keys it must hold).
RESULTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "attack": ("metrics.json", ATTACK_KEYS),  # what the table scripts read (advrl/eval/sweep.py)
    "eval_policy": ("policy_eval.json", ("policy", "seeds", "returns", "mean")),
    "eval_world_model": ("world_model_eval.json", ("seeds", "targets")),
    "rollout": ("rollout.json", ("episodes",)),
}
FINISHED = "finished.json"


# --- finished jobs ---------------------------------------------------------------------------
def config_digest(cfg: DictConfig) -> str:
    """sha256 of the resolved config (all of it but `skip_finished`, which does not change results)."""
    d = OmegaConf.to_container(cfg, resolve=True)
    d.pop("skip_finished", None)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()


def finished_result(cfg: DictConfig, run_dir: Path) -> dict | None:
    """The result an earlier run of this very job left in `run_dir`, if it verifies; else None.

    Verifies: ``finished.json`` parses, was made by the same config (digest), names the result
    file with its sha256, and the result file has that sha256, parses, and holds the task's keys.
    """
    spec = RESULTS.get(str(cfg.task))
    if spec is None:
        return None
    name, keys = spec
    result, record = run_dir / name, run_dir / FINISHED
    if not record.is_file():
        if result.is_file():
            log.info("%s has no record of a finished run (%s): redoing the job", result, FINISHED)
        return None
    try:
        rec = json.loads(record.read_text(encoding="utf-8"))
        if not isinstance(rec, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as e:
        log.warning("%s is unreadable (%s): redoing the job", record, e)
        return None
    if rec.get("config_sha256") != config_digest(cfg):
        log.info("%s was made by another config: redoing the job", result)
        return None
    if rec.get("file") != name or not result.is_file() or sha256_file(result) != rec.get("sha256"):
        log.warning("%s is missing or is not the file its run finished with (truncated or changed): "
                    "redoing the job", result)
        return None
    try:
        out = json.loads(result.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        log.warning("%s is not valid JSON (%s): redoing the job", result, e)
        return None
    missing = [k for k in keys if not isinstance(out, dict) or k not in out]
    if missing:
        log.warning("%s lacks %s: redoing the job", result, missing)
        return None
    return out


def record_finished(cfg: DictConfig, run_dir: Path) -> None:
    """Written last, after the task's result: the job in `run_dir` finished with this config."""
    spec = RESULTS.get(str(cfg.task))
    if spec is None or not (run_dir / spec[0]).is_file():
        return
    atomic_write_json(run_dir / FINISHED, {
        "task": str(cfg.task), "file": spec[0], "sha256": sha256_file(run_dir / spec[0]),
        "config_sha256": config_digest(cfg), "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    })


# --- running -------------------------------------------------------------------------------------
def execute(cfg: DictConfig, run_dir: Path) -> dict:
    """Validate, record and run one task; returns the task's summary dict.

    A job that already finished in `run_dir` with the same config is not run again (see the
    module docstring); its stored result is returned.
    """
    import lightning

    from advrl.utils.runinfo import write_run_record

    validate(cfg)
    if "policy" in cfg and int(cfg.env.action_repeat) != int(cfg.policy.action_repeat):
        log.warning("policy %s was trained at action repeat %d; env.action_repeat=%d is used", cfg.policy.name,
                    int(cfg.policy.action_repeat), int(cfg.env.action_repeat))
    run_dir = Path(run_dir)
    if cfg.get("skip_finished", False):
        done = finished_result(cfg, run_dir)
        if done is not None:
            log.info("already finished: %s", run_dir / RESULTS[str(cfg.task)][0])
            return done
    # From here on the directory holds a run that has not finished (whatever it held before).
    (run_dir / FINISHED).unlink(missing_ok=True)
    if cfg.torch_threads:
        import torch

        torch.set_num_threads(int(cfg.torch_threads))
    lightning.seed_everything(int(cfg.seed), workers=True, verbose=False)
    write_run_record(cfg, run_dir)
    task = importlib.import_module(f"advrl.tasks.{cfg.task}")
    out = task.run(cfg, run_dir)
    record_finished(cfg, run_dir)
    return out


def error_line(e: BaseException) -> str | None:
    """The one line that reports a known error, or None for an unexpected one (a traceback)."""
    if isinstance(e, USER_ERRORS):
        return f"advrl: error: {e}"
    if isinstance(e, OSError) and e.errno in DISK_FULL:
        where = f" while writing {e.filename}" if e.filename else ""
        return (f"advrl: error: disk full{where} ({e.strerror or e}); the files already there are kept whole: "
                f"free some space and run it again")
    return None


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> dict | None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        return execute(cfg, run_dir)
    except (*USER_ERRORS, OSError) as e:
        line = error_line(e)
        if line is None:
            raise
        print(line, file=sys.stderr)
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            # A sweep job must not exit its launcher's worker process (that aborts the whole
            # sweep, running jobs included): Hydra records the job as failed, the others go on.
            raise
        sys.exit(2)


if __name__ == "__main__":
    main()
