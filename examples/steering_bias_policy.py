"""An example of your own policy for the attack: the shipped A2C with a constant steering bias.

Any class (or factory) works that returns a `torch.nn.Module` with a differentiable
``act(obs (B, K, 96, 96)) -> (B, 3)`` env actions (`advrl.policy.custom.DrivingPolicy`):

    PYTHONPATH=examples python -m advrl.run +experiment=straight policy=custom \\
        policy._target_=steering_bias_policy.SteeringBiasPolicy +policy.args.bias=0.05

`policy.action_repeat` and `policy.frame_stack` (conf/policy/custom.yaml: 2 and 4) must be what
the policy was trained at; `policy.checkpoint`, when set, reaches the constructor as `checkpoint`.
"""

from __future__ import annotations

import torch

from advrl.policy.checkpoint import load_policy
from advrl.policy.config import ASSET_CHECKPOINT


class SteeringBiasPolicy(torch.nn.Module):
    def __init__(self, bias: float = 0.0, checkpoint: str | None = None):
        super().__init__()
        self.net = load_policy("a2c", checkpoint or ASSET_CHECKPOINT)
        self.register_buffer("bias", torch.tensor([float(bias), 0.0, 0.0]))

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        a = self.net.act(obs) + self.bias
        return torch.cat([a[:, :1].clamp(-1.0, 1.0), a[:, 1:]], dim=1)
