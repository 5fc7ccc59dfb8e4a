"""Shared setup of the geometry tests: headless pygame and one torch thread."""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


@pytest.fixture(scope="package", autouse=True)
def _one_torch_thread():
    """The warps here are tiny (a few 96x96 images): on a busy 2-core machine several intra-op
    threads only contend (3x slower); one thread is faster. Restored afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
