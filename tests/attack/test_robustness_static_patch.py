"""task=robustness lays one patch on the ground: a run of attack.mode=digital (a patch per
decision, pasted into the observations) is refused in one line, before anything is built."""

from __future__ import annotations

import numpy as np
import pytest
from omegaconf import OmegaConf

import advrl.tasks.robustness as robustness
from advrl.config.schema import ConfigError


def _attack_run(path, compose_cfg, mode: str):
    """A task=attack run directory of attack.mode=`mode` (its config.yaml and patch.npy)."""
    path.mkdir()
    cfg = OmegaConf.to_container(compose_cfg(["+experiment=straight", f"attack.mode={mode}"]), resolve=True)
    OmegaConf.save(OmegaConf.create(cfg), path / "config.yaml")
    np.save(path / "patch.npy", np.zeros(tuple(cfg["attack"]["patch_hw"]), np.float32))
    return path


def test_robustness_refuses_a_digital_run_in_one_line(tmp_path, compose_cfg, typed_cfg, monkeypatch):
    monkeypatch.setattr(robustness, "build_attack", lambda *a: pytest.fail("the digital run was built"))
    run = _attack_run(tmp_path / "digital", compose_cfg, "digital")
    cfg = typed_cfg(["task=robustness", f"robustness.run_dir={run}"])
    want = (f"{run}: an attack.mode=digital run (a patch per decision, pasted into the observations): "
            f"task=robustness lays one patch on the ground; allowed a run of a static patch, "
            f"attack.mode=closed_loop, imagination, search, ensemble")
    for step in (robustness.input_digests, lambda c: robustness.run(c, tmp_path / "out")):
        with pytest.raises(ConfigError) as e:
            step(cfg)
        assert str(e.value) == want


@pytest.mark.parametrize("mode", ["closed_loop", "imagination", "search", "ensemble"])
def test_robustness_reads_a_static_patchs_run(tmp_path, compose_cfg, typed_cfg, mode):
    run = _attack_run(tmp_path / mode, compose_cfg, mode)
    src, acfg, patch, _ = robustness.read_trusted_run(typed_cfg(["task=robustness", f"robustness.run_dir={run}"]))
    assert src == run and acfg.attack.mode == mode and patch.shape == tuple(acfg.attack.patch_hw)
