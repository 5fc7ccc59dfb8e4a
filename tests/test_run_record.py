"""run.json's command and overrides come from Hydra's config for the job, the same under every
launcher (a Ray worker's or joblib's own command line is not the job's); outside Hydra, the process's."""

from __future__ import annotations

import sys

import pytest
from omegaconf import open_dict

from advrl.utils.runinfo import job_command, run_record
from tests.test_launchers import compose_hydra


@pytest.fixture
def hydra_job():
    """hydra_job(overrides, mode, num) -> the job's config, set as Hydra sets it for the job (with the
    `hydra.mode=<mode>` override Hydra adds itself)."""
    from hydra.core.hydra_config import HydraConfig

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
