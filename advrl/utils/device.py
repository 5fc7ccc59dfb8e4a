"""One key picks the device: `device=auto` (CUDA when present, else CPU), `cpu` or `cuda`."""

from __future__ import annotations

import contextlib

import torch

from advrl.config.schema import ConfigError


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device='cuda' but no CUDA device is available: use device=auto or device=cpu")
    if name not in ("cpu", "cuda"):
        raise ConfigError(f"device={name!r} is not allowed: choose one of auto, cpu, cuda")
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
