"""device=cuda: the whole attack on the GPU (the policy, the world model and g, the patch's warps
and composites, the optimiser), the simulator on the CPU; without CUDA, one line naming the key."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from advrl.config.schema import ConfigError
from advrl.utils.device import resolve_device
from tests.test_attack_cli import attack_args, run_cli, tiny_world  # noqa: F401  (fixture)

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is here")
def test_device_cuda_without_cuda_is_one_line_naming_the_key(tmp_path, tiny_world):  # noqa: F811
    with pytest.raises(ConfigError, match=r"^device=cuda but this torch sees no CUDA device.*device=cpu$"):
        resolve_device("cuda")
    with pytest.raises(ConfigError, match="world_model.device=cuda"):
        resolve_device("cuda", key="world_model.device")
    p = run_cli(attack_args(tmp_path / "r", tiny_world, tmp_path / "cache", extra=["device=cuda"]))
    assert p.returncode == 2
    line = p.stderr.strip().splitlines()[-1]
    assert "device=cuda" in line and "no CUDA device" in line, line
    assert not (tmp_path / "r" / "attack_state.pt").exists()


def test_device_auto_and_cpu():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ConfigError, match="device='tpu' is not allowed"):
        resolve_device("tpu")


@needs_cuda
def test_a_tiny_attack_runs_wholly_on_the_gpu(tmp_path, tiny_world, monkeypatch):  # noqa: F811
    import advrl
    import advrl.attack.closed_loop as CL

    seen = {"paste": set(), "warp": set(), "g": set(), "act": set()}
    paste, warp, transfer = CL._paste_on_grids, CL._patch_frames, CL.g_transfer

    def spy(name, fn, arg):
        def wrapped(*a, **k):
            out = fn(*a, **k)
            seen[name].add((out if arg is None else a[arg]).device.type)
            return out
        return wrapped

    monkeypatch.setattr(CL, "_paste_on_grids", spy("paste", paste, None))
    monkeypatch.setattr(CL, "_patch_frames", spy("warp", warp, None))
    monkeypatch.setattr(CL, "g_transfer", spy("g", transfer, None))
    args = [a for a in attack_args(tmp_path / "r", tiny_world, tmp_path / "cache", iterations=3)
            if not a.startswith("hydra.")]
    cfg = advrl.compose(*args, "device=cuda", "attack.select_every=2")
    with advrl.PhysicalPatchAttack(cfg) as attack:
        assert attack.setup.device.type == "cuda"
        assert {p.device.type for p in attack.setup.policy.parameters()} == {"cuda"}
        assert {p.device.type for p in attack.setup.world.parameters()} == {"cuda"}
        result = attack.generate(progress=False)
        metrics = attack.metrics(result, attack.evaluate(result.patch))
    assert result.patch.device.type == "cuda" and result.iterations_run == 3
    assert seen["paste"] == {"cuda"} and seen["warp"] == {"cuda"} and seen["g"] == {"cuda"}
    assert np.isfinite(result.state.losses).all() and len(result.state.checks) == 2
    assert isinstance(metrics["runs"]["attack"]["success"], bool)
    # the GPU's first loss is close to the CPU's (the same start patch; the GPU's float rounding differs)
    cpu = advrl.compose(*args, "device=cpu", "attack.iterations=1")
    with advrl.PhysicalPatchAttack(cpu) as attack:
        first = attack.generate(progress=False).state.losses[0]
    assert result.state.losses[0] == pytest.approx(first, rel=0.05)  # cuDNN (TF32 convolutions) vs the CPU
