"""run.json's command and overrides come from Hydra's config for the job, the same under every
launcher (a Ray worker's or joblib's own command line is not the job's); outside Hydra, the process's."""

from __future__ import annotations

import subprocess
import sys

import pytest
from omegaconf import open_dict

from advrl.utils import install, runinfo
from advrl.utils.runinfo import PROGRAM_ENV, git_commit, job_command, program_name, run_record
from tests.test_launchers import compose_hydra


@pytest.fixture
def hydra_job(monkeypatch):
    """hydra_job(overrides, mode, num) -> the job's config, set as Hydra sets it for the job (with the
    `hydra.mode=<mode>` override Hydra adds itself); no CLI recorded how it was invoked."""
    from hydra.core.hydra_config import HydraConfig

    monkeypatch.delenv(PROGRAM_ENV, raising=False)
    before = HydraConfig.instance().cfg

    def _set(overrides, mode, num=None):
        cfg = compose_hydra(overrides)
        with open_dict(cfg.hydra):
            cfg.hydra.mode = mode
            cfg.hydra.overrides.hydra.append(f"hydra.mode={mode.name}")
            if num is not None:
                cfg.hydra.job.num = num
        HydraConfig.instance().set_config(cfg)
        return cfg

    yield _set
    HydraConfig.instance().cfg = before


def test_a_sweep_job_records_its_own_overrides_not_the_workers_command_line(hydra_job, monkeypatch):
    from hydra.types import RunMode

    monkeypatch.setattr(sys, "argv", ["/x/ray/_private/workers/default_worker.py", "--node-ip-address=10.0.0.1"])
    cfg = hydra_job(["seed=1", "attack.eps=0.5", "hydra/launcher=ray_local", "hydra.sweep.dir=/s"],
                    RunMode.MULTIRUN, num=1)
    record = run_record(cfg)
    assert record["overrides"] == ["seed=1", "attack.eps=0.5"]
    assert record["command"] == "python -m advrl.run seed=1 attack.eps=0.5"
    assert record["hydra_overrides"] == ["hydra/launcher=ray_local", "hydra.sweep.dir=/s", "hydra.mode=MULTIRUN"]
    assert record["mode"] == "multirun" and record["job_num"] == 1
    assert record["launcher"] == "hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher"
    assert record["seeds"]["seed"] == 1


def test_every_launcher_records_the_same_command(hydra_job):
    from hydra.types import RunMode

    commands = set()
    for launcher in ("joblib_local", "basic", "ray_local", "slurm", "submitit_local"):
        hydra_job(["seed=2", f"hydra/launcher={launcher}"], RunMode.MULTIRUN, num=0)
        out = job_command()
        assert out["launcher"] and out["hydra_overrides"] == [f"hydra/launcher={launcher}", "hydra.mode=MULTIRUN"]
        commands.add(out["command"])
    assert commands == {"python -m advrl.run seed=2"}


def test_a_single_run_records_the_command_as_typed_quoted_for_the_shell(hydra_job):
    from hydra.types import RunMode

    hydra_job(["hydra.run.dir=/runs/a b", "task=rollout", "+policy.args.name=x y"], RunMode.RUN)
    out = job_command()  # hydra.mode=RUN, added by Hydra, is not part of it
    assert out["command"] == "python -m advrl.run 'hydra.run.dir=/runs/a b' task=rollout '+policy.args.name=x y'"
    assert out["overrides"] == ["task=rollout", "+policy.args.name=x y"] and out["mode"] == "run"
    assert "launcher" not in out and "job_num" not in out


def test_outside_hydra_the_process_command_line(monkeypatch):
    from hydra.core.hydra_config import HydraConfig

    monkeypatch.setattr(HydraConfig.instance(), "cfg", None)
    monkeypatch.setattr(sys, "argv", ["/x/bin/pytest", "-q"])
    assert job_command() == {"command": "pytest -q"}


def test_the_command_is_the_program_the_cli_was_invoked_as(hydra_job, monkeypatch):
    """`advrl.run.cli` puts how it was invoked into the environment, which a launcher's job processes inherit."""
    from hydra.types import RunMode

    assert program_name("/venv/bin/advrl") == "advrl"
    assert program_name("/src/advrl/run.py") == "python -m advrl.run"  # sys.argv[0] under `python -m advrl.run`
    hydra_job(["seed=2", "hydra/launcher=joblib_local"], RunMode.MULTIRUN, num=0)
    monkeypatch.setattr(sys, "argv", ["/x/loky/process_executor.py"])  # a job process's own command line
    monkeypatch.setenv(PROGRAM_ENV, "advrl")
    assert job_command()["command"] == "advrl seed=2"


def _git(*args, cwd):
    subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True,
                   env={"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
                        "GIT_COMMITTER_EMAIL": "t@t", "HOME": str(cwd), "PATH": "/usr/bin:/bin"})


def test_the_commit_is_the_checkouts_advrl_runs_from_or_honestly_none(tmp_path, monkeypatch):
    # an installed wheel: no checkout, whatever repository the working directory is in
    monkeypatch.setattr(install, "PACKAGE_DIR", tmp_path / "site-packages" / "advrl")
    assert git_commit() == {"commit": runinfo.NOT_A_CHECKOUT, "dirty": None, "checkout": None}
    # a source tree outside git
    tree = tmp_path / "outer" / "advrl-src"
    (tree / "advrl").mkdir(parents=True)
    (tree / "pyproject.toml").write_text('[project]\nname = "advrl"\n')
    monkeypatch.setattr(install, "PACKAGE_DIR", tree / "advrl")
    assert git_commit()["commit"] == runinfo.NOT_A_CHECKOUT
    # its files inside another repository (a venv's site-packages in some checkout): not that one's commit
    _git("init", "-q", cwd=tmp_path / "outer")
    _git("commit", "-q", "--allow-empty", "-m", "outer", cwd=tmp_path / "outer")
    assert git_commit()["commit"] == runinfo.NOT_A_CHECKOUT
    # a checkout of its own: its commit, run from anywhere
    _git("init", "-q", cwd=tree)
    _git("add", "pyproject.toml", cwd=tree)
    _git("commit", "-q", "-m", "advrl", cwd=tree)
    monkeypatch.chdir(tmp_path)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tree, capture_output=True, text=True).stdout.strip()
    assert git_commit() == {"commit": head, "dirty": False, "checkout": str(tree)}
