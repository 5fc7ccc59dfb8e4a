"""Shared test set-up: headless, offline, tiny configs composed with Hydra's compose API."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CONF_DIR = str(REPO / "conf")
PAPER_PPO = Path(os.environ.get("ADVRL_PAPER_PPO", REPO.parent / "shared" / "external" / "ppo_carracing_xtma.pkl"))


@pytest.fixture
def compose_cfg():
    """compose_cfg(overrides) -> DictConfig, composed as `python -m advrl.run` would."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from advrl.config.overrides import check_group_overrides
    from advrl.config.schema import register_configs

    register_configs()

    def _compose(overrides=()):
        check_group_overrides(overrides)  # as the CLI does before Hydra composes
        GlobalHydra.instance().clear()
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            return compose(config_name="config", overrides=list(overrides), return_hydra_config=False)

    yield _compose
    GlobalHydra.instance().clear()


@pytest.fixture
def typed_cfg(compose_cfg):
    """typed_cfg(overrides) -> the validated `Config` a task receives."""
    from advrl.config.schema import validate

    return lambda overrides=(): validate(compose_cfg(overrides))


@pytest.fixture
def paper_ppo_path():
    if not PAPER_PPO.is_file():
        pytest.skip(f"the paper's PPO file is not here ({PAPER_PPO})")
    return PAPER_PPO
