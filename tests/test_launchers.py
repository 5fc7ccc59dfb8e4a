"""Cluster launchers: conf/hydra/launcher/{slurm,ray_local}.yaml compose with their keys (ray_local
without the plugin installed, and without Hydra's schema-matching warning with it), the SLURM one
makes a valid sbatch script, and a tiny 2-job attack multirun finishes under submitit's local
executor (slow). Launching through Ray: tests/test_ray_launcher.py."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from omegaconf import OmegaConf

from tests.conftest import CONF_DIR, REPO


def compose_hydra(overrides=()):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from advrl.config.schema import register_configs

    register_configs()
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            return compose(config_name="config", overrides=list(overrides), return_hydra_config=True)
    finally:
        GlobalHydra.instance().clear()


def test_default_launcher_is_joblib_two_at_a_time():
    cfg = compose_hydra()
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("JoblibLauncher") and launcher.n_jobs == 2


def test_slurm_launcher_composes_with_its_keys():
    cfg = compose_hydra(["hydra/launcher=slurm", "hydra.launcher.partition=gpu", "hydra.launcher.mem_gb=16"])
    launcher = cfg.hydra.launcher
    assert launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert launcher.partition == "gpu" and launcher.mem_gb == 16
    for key in ("partition", "timeout_min", "cpus_per_task", "gpus_per_node", "mem_gb"):
        assert key in launcher, key
    assert launcher.timeout_min > 0 and launcher.cpus_per_task >= 1
    assert "export SDL_VIDEODRIVER=dummy" in launcher.setup
    assert "n_jobs" not in launcher  # the joblib launcher's key does not leak into other launchers
    # defaults: the cluster's default partition, no GPU asked for
    d = compose_hydra(["hydra/launcher=slurm"]).hydra.launcher
    assert d.partition is None and d.gpus_per_node is None


def test_slurm_config_makes_a_valid_sbatch_script(tmp_path, monkeypatch):
    """The composed keys go through submitit's own parameter checks into #SBATCH lines (no cluster:
    submitit's srun detection is bypassed; the key mapping is the Hydra launcher's)."""
    import submitit
    from hydra_plugins.hydra_submitit_launcher.config import BaseQueueConf

    monkeypatch.setattr(submitit.SlurmExecutor, "affinity", classmethod(lambda cls: 1))
    cfg = compose_hydra(["hydra/launcher=slurm", "hydra.launcher.partition=gpu", "hydra.launcher.gpus_per_node=1"])
    params = OmegaConf.to_container(cfg.hydra.launcher, resolve=False)
    params.pop("_target_")
    params.update(submitit_folder=str(tmp_path / "%j"), name="advrl")
    executor = submitit.AutoExecutor(cluster="slurm", folder=params.pop("submitit_folder"),
                                     slurm_max_num_timeout=params.pop("max_num_timeout"))
    base = set(OmegaConf.structured(BaseQueueConf).keys())
    executor.update_parameters(**{k if k in base else f"slurm_{k}": v for k, v in params.items()})
    text = executor._executor._make_submission_file_text("python -m advrl.run", "uid")
    for line in ("#SBATCH --partition=gpu", "#SBATCH --cpus-per-task=2", "#SBATCH --gpus-per-node=1",
                 "#SBATCH --mem=8GB", "#SBATCH --time=240", "export SDL_VIDEODRIVER=dummy"):
        assert line in text, (line, text)


def test_ray_launcher_composes_without_the_plugin():
    cfg = compose_hydra(["hydra/launcher=ray_local", "hydra.launcher.ray.init.address=auto"])
    launcher = cfg.hydra.launcher
    assert launcher._target_ == "hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher"
    assert launcher.ray.init.address == "auto"
    assert set(launcher) == {"_target_", "ray"} and set(launcher.ray) == {"init", "remote"}
    # a Ray started here by default; no object store size (ray.init refuses one when it joins a cluster)
    d = compose_hydra(["hydra/launcher=ray_local"]).hydra
    assert d.launcher.ray.init.address is None and d.launcher.ray.init.object_store_memory is None
    # one CPU a job (torch_threads=1): two jobs at a time on two cores; a fresh, headless worker per job
    remote = d.launcher.ray.remote
    assert remote.num_cpus == 1 and remote.num_gpus == 0 and remote.max_calls == 1
    assert remote.runtime_env.env_vars.SDL_VIDEODRIVER == "dummy"
    # the callback that checks the address and starts Ray (advrl/utils/ray_launcher.py)
    assert d.callbacks.ray_start._target_ == "advrl.utils.ray_launcher.StartRay"
    assert not compose_hydra().hydra.callbacks  # only with ray_local


def test_ray_launcher_does_not_share_the_plugins_config_name():
    """A config file named like the plugin's (hydra/launcher/ray) is matched against its schema, with a
    deprecation warning at every launch."""
    import warnings

    assert not (REPO / "conf" / "hydra" / "launcher" / "ray.yaml").exists()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        compose_hydra(["hydra/launcher=ray_local"])
    assert not [w for w in caught if "ConfigStore schema" in str(w.message)]


def test_ray_is_an_optional_extra():
    import tomllib

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert any("ray" in d for d in project["optional-dependencies"]["ray"])
    assert not any("ray" in d for d in project["dependencies"])
    assert not any("ray" in d for d in project["optional-dependencies"]["dev"])  # `make setup` stays lean
    assert any(d.startswith("hydra-submitit-launcher") for d in project["optional-dependencies"]["dev"])


@pytest.mark.slow
def test_submitit_local_multirun_of_two_tiny_attacks(tmp_path):
    import torch

    from advrl.world_model.checkpoint import save_world_model
    from advrl.world_model.dynamics import CarDynamics
    from advrl.world_model.mdrnn import MDRNN
    from advrl.world_model.vae import VAE

    torch.manual_seed(0)
    world = tmp_path / "wm"
    save_world_model(world, VAE(latent=32, resolution=64, channels=(4, 8, 8, 8)),
                     MDRNN(latent=32, hidden=16, gaussians=2), CarDynamics(hidden=16, action_repeat=2),
                     frame_size=96, action_repeat=2, command="tests: tiny random world model")
    sweep = tmp_path / "sweep"
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    p = subprocess.run([sys.executable, "-m", "advrl.run", "-m", "+experiment=straight", "attack.T=10", "eval.robust.conditions=2",
                        "attack.iterations=2", "eval.random_patches=1", "seed=0,1", "torch_threads=1",
                        f"world_model.checkpoint={world}", f"scenario.cache_dir={tmp_path / 'cache'}",
                        "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=15",
                        "hydra.launcher.cpus_per_task=1", f"hydra.sweep.dir={sweep}"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    metrics = [json.loads((sweep / str(i) / "metrics.json").read_text()) for i in (0, 1)]
    assert all(m["scenario"] == "straight" and m["iterations"] == 2 for m in metrics)
    assert (sweep / ".submitit").is_dir()  # submitit ran them, not the default launcher
    from advrl.eval.sweep import finished_results

    jobs, problems = finished_results(sweep)
    assert len(jobs) == 2 and problems == []
