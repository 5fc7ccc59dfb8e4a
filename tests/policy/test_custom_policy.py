"""policy=custom: any class following `DrivingPolicy`, from the command line; bad targets are one line."""

from __future__ import annotations

import pytest
import torch

from advrl.config.schema import ConfigError
from tests.test_attack_cli import attack_args, tiny_world  # noqa: F401  (fixture)

CUSTOM = ["policy=custom", "policy._target_=advrl.policy.custom.ShippedA2C"]


class WrongShape(torch.nn.Module):
    def act(self, obs):
        return obs.mean(dim=(2, 3))  # (B, K): not env actions


class Broken(torch.nn.Module):
    def __init__(self, width: int = 3):
        super().__init__()
        self.width = width

    def act(self, obs):
        return torch.zeros(obs.shape[0], 3) @ torch.zeros(self.width, 3)


def test_a_custom_policy_is_attacked_as_the_same_network_by_name(tmp_path, tiny_world):  # noqa: F811
    """The shipped A2C behind the custom interface gives policy=a2c's numbers."""
    import advrl

    args = [a for a in attack_args(tmp_path / "r", tiny_world, tmp_path / "cache", iterations=3) if "hydra." not in a]
    out = {}
    for name, extra in (("a2c", []), ("custom", CUSTOM)):
        with advrl.PhysicalPatchAttack(advrl.compose(*args, *extra)) as attack:
            result = attack.generate(progress=False)
            out[name] = attack.metrics(result, attack.evaluate(result.patch))
    for m in out.values():
        for key in ("timing", "policy", "policy_checkpoint", "inputs", "digest"):
            m.pop(key)
    assert out["custom"] == out["a2c"]


@pytest.mark.parametrize("overrides, words", [
    (["policy=custom"], "policy=custom needs policy._target_"),
    (["policy=custom", "policy._target_=no_such_pkg.Policy"], "policy._target_='no_such_pkg.Policy' cannot be built"),
    (["policy=custom", "policy._target_=torch.nn.Identity"], "gave a Identity, not a driving policy"),
    (["policy=custom", f"policy._target_={__name__}.WrongShape"], "act on a (1, 4, 96, 96) frame stack gave (1, 4)"),
    (["policy=custom", f"policy._target_={__name__}.Broken", "+policy.args.width=2"],
     "act on a (1, 4, 96, 96) frame stack failed: RuntimeError"),
])
def test_a_target_that_is_not_a_driving_policy_is_one_line_naming_it(typed_cfg, overrides, words):
    from advrl.attack.setup import load_policy

    with pytest.raises(ConfigError) as e:
        load_policy(typed_cfg(["+experiment=straight", *overrides]), "cpu")
    assert words in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_the_example_policy_loads_and_steers_by_its_bias(typed_cfg, monkeypatch):
    """examples/steering_bias_policy.py, as its docstring's command loads it."""
    from advrl.attack.setup import load_policy
    from tests.conftest import REPO

    monkeypatch.syspath_prepend(str(REPO / "examples"))
    base = typed_cfg(["+experiment=straight", "policy=custom",
                      "policy._target_=steering_bias_policy.SteeringBiasPolicy"])
    biased = typed_cfg(["+experiment=straight", "policy=custom",
                        "policy._target_=steering_bias_policy.SteeringBiasPolicy", "+policy.args.bias=0.05"])
    obs = torch.rand(2, 4, 96, 96) * 2 - 1
    a0, a1 = (load_policy(c, "cpu")[0].act(obs) for c in (base, biased))
    torch.testing.assert_close(a1[:, 0], (a0[:, 0] + 0.05).clamp(-1, 1))
    torch.testing.assert_close(a1[:, 1:], a0[:, 1:])
