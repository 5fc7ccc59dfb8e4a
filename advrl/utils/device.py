"""One key picks the device: `device=auto` (CUDA when present, else CPU), `cpu` or `cuda`."""

from __future__ import annotations

import contextlib

import torch

from advrl.config.schema import ConfigError


def resolve_device(name: str, key: str = "device") -> torch.device:
    """`key`'s value (auto, cpu, cuda) -> the torch device; one `ConfigError` line naming `key` when
    it is not allowed, or is cuda where this torch sees no CUDA device.

    With cuda the attack runs wholly on the GPU (the policy, the world model with g, the patch's
    warps and composites, the optimiser); only the simulator (Box2D and its renderer) is on the CPU.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda"):
        raise ConfigError(f"{key}={name!r} is not allowed: choose one of auto, cpu, cuda")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"{key}=cuda but this torch sees no CUDA device (torch.cuda.is_available() is False, "
                          f"torch {torch.__version__}): use {key}=auto or {key}=cpu")
    return torch.device(name)


@contextlib.contextmanager
def torch_threads(n: int | None):
    """torch's intra-op thread count set to n inside the block (None or 0: unchanged), restored after."""
    old = torch.get_num_threads()
    if n:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)
