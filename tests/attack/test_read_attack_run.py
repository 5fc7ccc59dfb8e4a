"""An attack run's directory read back (task=robustness's input), also one recorded with older key names."""

from __future__ import annotations

import numpy as np
import pytest
from omegaconf import OmegaConf

from advrl.attack.report import RENAMED_KEYS, read_attack_run
from advrl.io import ArtifactError


def _run_dir(tmp_path, compose_cfg, rename=False, patch=None):
    cfg = OmegaConf.to_container(compose_cfg(["+experiment=left", "attack.eps=0.5"]), resolve=True)
    if rename:  # as an advrl with the older names recorded it
        for old, new in RENAMED_KEYS.items():
            group = cfg
            for part in old.split(".")[:-1]:
                group = group[part]
            group[old.rsplit(".", 1)[1]] = group.pop(new.rsplit(".", 1)[1])
    OmegaConf.save(OmegaConf.create(cfg), tmp_path / "config.yaml")
    np.save(tmp_path / "patch.npy", np.zeros((25, 30), np.float32) if patch is None else patch)
    return tmp_path


@pytest.mark.parametrize("rename", [False, True])
def test_an_attack_run_reads_back_as_the_typed_config(tmp_path, compose_cfg, rename):
    cfg, patch, metrics = read_attack_run(_run_dir(tmp_path, compose_cfg, rename))
    assert cfg.task == "attack" and cfg.scenario.kind == "left" and cfg.attack.eps == 0.5
    assert cfg.world_model.device == "cpu" and cfg.world_model.torch_threads == 1
    assert patch.shape == (25, 30) and metrics is None


def test_a_patch_outside_the_runs_eps_is_refused_by_name(tmp_path, compose_cfg):
    run = _run_dir(tmp_path, compose_cfg, patch=np.full((25, 30), 0.9, np.float32))
    with pytest.raises(ArtifactError, match=r"patch.npy: expected a finite \(25, 30\) patch within \+-0.5"):
        read_attack_run(run)
