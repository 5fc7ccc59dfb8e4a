"""The one entry point: `python -m advrl.run [task=...] [overrides]`.

Builds the config with Hydra, takes the run directory's lock (one run per directory), refuses a
link in that directory or another task's run there (`advrl.io.run_dir`), records the run,
validates it, dispatches on `cfg.task` to `advrl.tasks.<task>.run(cfg, run_dir)`, and
turns the project's known errors (bad config, missing or corrupt files, a full disk, a directory
that cannot be written, Hydra's own stage included) into one line on stderr and exit status 2;
Ctrl-C ends with one line saying how to resume.

Finished jobs are not redone: a task with one result file (its `RESULT`: the attack's metrics.json,
...) that returns leaves ``finished.json`` beside it (`advrl.io.results`: the result's sha256, the
digest of the config less what cannot change the result, and the digests of the files it read:
policy, world model, scenario cache; `advrl.io.digest`). Started again in the same directory
(a re-run sweep, `hydra.run.dir=...`) with `skip_finished=true` (the default), the job logs
``already finished: <result>`` and returns the stored result without recomputing when that
record, the config's digest, the input files' digests, the result's sha256 and its required keys
all check out; anything else (no record, another config, a changed input file, a truncated or
edited result) is redone, saying why in one line.
"""

from __future__ import annotations

import errno
import importlib
import logging
import os
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.errors import CompactHydraException, MissingConfigException
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from advrl.attack.errors import WorkerError
from advrl.config.overrides import CONF_DIR as PACKAGE_CONF_DIR
from advrl.config.overrides import check_group_overrides
from advrl.config.schema import TASKS, Config, ConfigError, register_configs, validate
from advrl.io import ArtifactError, atomic_write_text, background
from advrl.io import digest as digests
from advrl.io.lock import run_dir_lock
from advrl.io.results import FINISHED, read_result, write_finished
from advrl.io.run_dir import LinkRefused, check_task, refuse_links
from advrl.utils.install import missing_launcher_line
from advrl.utils.runinfo import PROGRAM_ENV, program_name

log = logging.getLogger("advrl")
register_configs()

# Errors that mean "bad input", reported as one line, never a traceback; a simulator worker that
# failed or died too (its line names the worker and why).
USER_ERRORS: tuple[type[BaseException], ...] = (ConfigError, ArtifactError, FileNotFoundError, WorkerError)
# OSErrors that mean the disk (or the quota) is full: also one line (atomic writes kept the old files).
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
# OSErrors that mean a file or directory cannot be read or made where it must be: one line naming it.
NOT_WRITABLE = (errno.EACCES, errno.EPERM, errno.EROFS)
IN_THE_WAY = (errno.ENOTDIR, errno.EEXIST, errno.EISDIR)
TRAININGS = ("train_policy", "train_world_model")  # resumed with resume=true



def task_module(name: str):
    """`advrl.tasks.<name>`: its `run(cfg, run_dir)`, and where it ends with one JSON result its
    `RESULT` (file in the run directory, keys it must hold) and `input_digests(cfg)`."""
    return importlib.import_module(f"advrl.tasks.{name}")


# --- finished jobs ---------------------------------------------------------------------------
def config_digest(cfg: Config) -> str:
    """sha256 of the resolved config less what cannot change a result (`advrl.io.digest`)."""
    return digests.config_digest(cfg.as_dict())


def input_digests(cfg: Config) -> digests.InputDigests:
    """The digests of the files the task's result depends on besides its config (the task's
    `input_digests`; none for a task without one)."""
    task = task_module(cfg.task)
    return task.input_digests(cfg) if hasattr(task, "input_digests") else {}


def finished_result(cfg: Config, run_dir: Path) -> dict | None:
    """The result an earlier run of this very job left in `run_dir`, if it verifies; else None
    (and one line saying why the job is redone).

    Verifies: ``finished.json`` names the result file with its sha256, was made by the same
    config and from the same input files (their digests), and the result has that sha256,
    parses as a JSON object and holds the task's keys.
    """
    spec = getattr(task_module(cfg.task), "RESULT", None)
    if spec is None:
        return None
    name, keys = spec
    result = run_dir / name
    if not (run_dir / FINISHED).is_file():
        if result.is_file():
            log.info("%s has no record of a finished run (%s): redoing the job", result, FINISHED)
        return None
    try:
        out, record = read_result(run_dir, name)
    except ArtifactError as e:
        log.warning("%s: redoing the job", e)
        return None
    if record.get("config_sha256") != config_digest(cfg):
        log.info("%s was made by another config: redoing the job", result)
        return None
    changed = digests.changed_inputs(record.get("inputs"), input_digests(cfg))
    if changed:
        log.info("%s was made from other files than this run's (%s changed since): redoing the job", result,
                 ", ".join(changed))
        return None
    missing = [k for k in keys if k not in out]
    if missing:
        log.warning("%s lacks %s: redoing the job", result, missing)
        return None
    return out


def record_finished(cfg: Config, run_dir: Path) -> None:
    """Written last, after the task's result: the job in `run_dir` finished with this config and these inputs."""
    spec = getattr(task_module(cfg.task), "RESULT", None)
    if spec is None or not (run_dir / spec[0]).is_file():
        return
    write_finished(run_dir, cfg.task, spec[0], config_digest(cfg), input_digests(cfg))


# --- running -------------------------------------------------------------------------------------
def execute(cfg: DictConfig, run_dir: Path) -> dict:
    """Validate, record and run one task; returns the task's summary dict.

    The task receives the typed config validation builds (`advrl.config.schema.Config`). A job
    that already finished in `run_dir` with the same config and input files is not run again
    (see the module docstring); its stored result is returned.
    """
    import lightning
    import torch

    from advrl.utils.runinfo import write_run_record

    config = validate(cfg)
    if config.env.action_repeat != config.policy.action_repeat:
        log.warning("policy %s was trained at action repeat %d; env.action_repeat=%d is used", config.policy.name,
                    config.policy.action_repeat, config.env.action_repeat)
    run_dir = Path(run_dir)
    if config.skip_finished:
        done = finished_result(config, run_dir)
        if done is not None:
            log.info("already finished: %s", run_dir / task_module(config.task).RESULT[0])
            return done
    # From here on the directory holds a run that has not finished (whatever it held before).
    (run_dir / FINISHED).unlink(missing_ok=True)
    torch.set_num_threads(config.torch_threads)
    lightning.seed_everything(config.seed, workers=True, verbose=False)
    write_run_record(cfg, run_dir)
    out = task_module(config.task).run(config, run_dir)
    background.raise_noted()  # run.log or a TensorBoard event file could not be written: not finished
    record_finished(config, run_dir)
    return out


def _behind(e: BaseException, kind: type[BaseException]) -> BaseException | None:
    """The `kind` error behind `e` (itself, or its cause: logging's handler set-up wraps the file's error)."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, kind):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def _os_error(e: BaseException) -> OSError | None:
    """The OSError behind `e`, naming the file TensorBoard was writing when it names none."""
    os_error = _behind(e, OSError)
    return None if os_error is None else background.name_written_file(os_error)


def error_line(e: BaseException) -> str | None:
    """The one line that reports a known error, or None for an unexpected one (a traceback)."""
    if isinstance(e, USER_ERRORS):
        return f"advrl: error: {e}"
    link = _behind(e, LinkRefused)  # run.log, refused while Hydra sets up logging
    if link is not None:
        return f"advrl: error: {link}"
    os_error = _os_error(e)
    if os_error is not None and os_error.errno in DISK_FULL:
        where = f" while writing {os_error.filename}" if os_error.filename else ""
        return (f"advrl: error: disk full{where} ({os_error.strerror or os_error}); the files already there are "
                f"kept whole: free some space and run it again")
    if os_error is not None and os_error.filename and os_error.errno in NOT_WRITABLE:
        return (f"advrl: error: cannot use {os_error.filename} ({os_error.strerror}): fix its permissions or "
                f"choose another place (the run's directory: hydra.run.dir=...)")
    if os_error is not None and os_error.filename and os_error.errno in IN_THE_WAY:
        return (f"advrl: error: cannot create {os_error.filename} ({os_error.strerror}): a file is in the way; "
                f"choose another path (the run's directory: hydra.run.dir=...)")
    return None


def interrupted_line(cfg: DictConfig, run_dir: Path) -> str:
    """What Ctrl-C prints: the run's saved progress is kept; how to pick it up."""
    resume = " resume=true" if cfg.task in TRAININGS and not cfg.get("resume", False) else ""
    return (f"advrl: interrupted: what {run_dir} holds is kept; to resume, run the same command with "
            f"hydra.run.dir={run_dir}{resume}")


def write_hydra_record(run_dir: Path, cfg: DictConfig) -> None:
    """What Hydra's `output_subdir` would hold (.hydra/config.yaml, hydra.yaml, overrides.yaml),
    written once this run holds the directory (conf/hydra/default.yaml turns Hydra's own off:
    Hydra writes it before any code of ours runs, so a second run would overwrite the first's)."""
    out = run_dir / ".hydra"
    atomic_write_text(out / "config.yaml", OmegaConf.to_yaml(cfg))
    atomic_write_text(out / "hydra.yaml", OmegaConf.to_yaml(HydraConfig.instance().cfg))
    atomic_write_text(out / "overrides.yaml", OmegaConf.to_yaml(HydraConfig.get().overrides.task))


# The configs ship inside the package (conf/ at the checkout's top is a link to them), so an
# installed advrl finds them; an absolute path, as Hydra resolves a relative one against the
# calling module's package.
CONF_DIR = str(PACKAGE_CONF_DIR)


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> dict | None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    background.clear()
    try:
        # a writer thread's error that is one line here is kept for that line, not printed as a traceback
        with background.quiet_threads(reported=lambda e: error_line(e) is not None), run_dir_lock(run_dir):
            # before anything is written: a link in the directory or another task's run there is refused
            refuse_links(run_dir)
            if cfg.task in TASKS:  # an unknown task is refused by name in `execute`
                check_task(run_dir, cfg.task)
            write_hydra_record(run_dir, cfg)
            return execute(cfg, run_dir)
    except KeyboardInterrupt:
        print(interrupted_line(cfg, run_dir), file=sys.stderr)
        sys.exit(130)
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
    except Exception:
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            # Hydra holds a sweep job's exception until the whole sweep has run: the traceback goes
            # into the job's run.log and the console now, so a failed job shows while the others run
            log.exception("job %s failed", run_dir)
        raise


def chosen_option(argv: list[str], group: str) -> str | None:
    """The option the command line `argv` chooses for config group `group` (its last ``group=option``,
    ``+group=`` or ``override`` form included), or None."""
    found = None
    for arg in argv:
        key, eq, value = arg.removeprefix("override ").lstrip("+~").partition("=")
        if eq and key == group:
            found = value
    return found


def missing_config_line(e: BaseException, argv: list[str]) -> str | None:
    """One line for a config that is not there: a launcher whose plugin is not installed
    (``hydra/launcher=slurm`` without the slurm extra: how to install it) or a group option that
    does not exist (``task=dance``: the options there are); None for any other composition error."""
    if not isinstance(e, MissingConfigException) or not e.missing_cfg_file:
        return None
    group, _, name = e.missing_cfg_file.rpartition("/")
    launcher = missing_launcher_line(chosen_option(argv, "hydra/launcher") or name, e.missing_cfg_file)
    if launcher is not None:
        return f"advrl: error: {launcher}"
    if group and e.options:
        return f"advrl: error: {group}={name} is not allowed: choose one of {', '.join(e.options)}"
    return None


def command_overrides(argv: list[str]) -> list[str]:
    """The overrides of the command line `argv`, parsed with Hydra's own argument parser (its
    flags, ``-m`` and ``-cn NAME``, left out)."""
    from hydra._internal.utils import get_args_parser

    args, rest = get_args_parser().parse_known_args(argv)
    return list(args.overrides or []) + [a for a in rest if not a.startswith("-")]


def cli() -> None:
    """`python -m advrl.run`: errors of Hydra's own stage (the run directory, its log file) end in
    one line too. Hydra prints those as tracebacks unless told to raise them (HYDRA_FULL_ERROR);
    told so, it raises its composition errors as well, which are printed here as Hydra would, but
    for a config that is not there (`missing_config_line`): one line and exit status 2, as for
    any bad value. How it was invoked (`advrl` or `python -m advrl.run`) goes to run.json."""
    os.environ["HYDRA_FULL_ERROR"] = "1"
    os.environ[PROGRAM_ENV] = program_name(sys.argv[0] if sys.argv else "")  # run.json's command, in every job
    if len(sys.argv) == 1:  # a bare `python -m advrl.run` explains itself instead of running a task
        sys.argv.append("--help")
    try:
        check_group_overrides(command_overrides(sys.argv[1:]))
    except ConfigError as e:
        print(f"advrl: error: {e}", file=sys.stderr)
        sys.exit(2)
    try:
        main()
    except CompactHydraException as e:
        line = missing_config_line(e, sys.argv[1:])
        if line is not None:
            print(line, file=sys.stderr)
            sys.exit(2)
        print(e, file=sys.stderr)
        if e.__cause__ is not None and type(e.__cause__).__module__.startswith("omegaconf"):
            print(e.__cause__, file=sys.stderr)
        sys.exit(1)
    except Exception as e:
        line = error_line(e)
        if line is None:
            raise
        print(line, file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    cli()
