from pathlib import Path

import pytest
import yaml

from advrl.config.schema import ConfigError
from advrl.world_model.config import WorldModelConfig

REPO = Path(__file__).resolve().parents[2]


def test_yaml_matches_defaults():
    d = yaml.safe_load((REPO / "conf" / "world_model" / "default.yaml").read_text())
    for key in ("checkpoint", "data_dir"):  # the task-level keys of the group (advrl.config.schema)
        d.pop(key, None)
    assert WorldModelConfig.from_dict(d) == WorldModelConfig()


@pytest.mark.parametrize("over, key", [
    ({"latent": 0}, "world_model.latent=0"),
    ({"resolution": 50}, "world_model.resolution=50"),
    ({"vae": {"lr": -1.0}}, "world_model.vae.lr=-1.0"),
    ({"mdrnn": {"mixture": "full"}}, "world_model.mdrnn.mixture='full'"),
    ({"collect": {"tau_min": 0.6, "tau_max": 0.5}}, "world_model.collect.tau_max=0.5"),
    ({"collect": {"workers": 0}}, "world_model.collect.workers=0"),
    ({"vae": {"nope": 1}}, "world_model.vae.nope"),
])
def test_bad_values_raise_one_line(over, key):
    with pytest.raises(ConfigError) as e:
        WorldModelConfig.from_dict(over)
    msg = str(e.value)
    assert msg.startswith(key), msg
    assert "allowed" in msg and "\n" not in msg
