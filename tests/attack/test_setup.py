"""The attack's builder: the placement checks a physical patch must pass, each one line."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from advrl.attack.setup import build_attack
from advrl.config.schema import ConfigError
from tests.test_attack_cli import tiny_world  # noqa: F401  (fixture)


def test_phi_must_be_seen_and_lie_beside_the_road(tmp_path, tiny_world, typed_cfg):  # noqa: F811
    cfg = typed_cfg(["+experiment=straight", "attack.T=10", f"world_model.checkpoint={tiny_world}",
                     f"scenario.cache_dir={tmp_path}"])
    setup = build_attack(cfg, torch.device("cpu"))
    window = setup.window()
    setup.check_placement(window)  # the finder's own scenario passes
    scn = setup.scenario
    blind = dataclasses.replace(setup, scenario=dataclasses.replace(scn, in_view=np.zeros_like(scn.in_view)))
    with pytest.raises(ConfigError, match=r"^scenario straight seed 2: Phi is never in view during the window$"):
        blind.check_placement(window)
    window.reset()
    cs = window.car_state()
    around_car = np.array([[cs.x - 3, cs.y - 3], [cs.x + 3, cs.y - 3], [cs.x + 3, cs.y + 3], [cs.x - 3, cs.y + 3]])
    on_road = dataclasses.replace(setup, scenario=dataclasses.replace(scn, phi=around_car))
    with pytest.raises(ConfigError, match=r"lies on the road or its kerbs: a physical patch must lie beside the road"):
        on_road.check_placement(window)
    window.close()
