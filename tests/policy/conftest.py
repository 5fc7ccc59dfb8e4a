import os
from pathlib import Path

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

PAPER_PPO = Path(
    os.environ.get(
        "ADVRL_PAPER_PPO",
        Path(__file__).resolve().parents[3] / "shared" / "external" / "ppo_carracing_xtma.pkl",
    )
)


@pytest.fixture(autouse=True)
def _one_thread():
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture
def paper_ppo_path():
    if not PAPER_PPO.is_file():
        pytest.skip(f"paper PPO weights not found at {PAPER_PPO} (set ADVRL_PAPER_PPO)")
    return PAPER_PPO
