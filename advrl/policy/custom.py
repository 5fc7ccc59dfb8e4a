"""Your own policy from the command line: ``policy=custom policy._target_=my_pkg.MyPolicy``.

`policy._target_` names a class or factory (imported, then called by Hydra's `instantiate`) with
the keyword arguments `policy.args` (``+policy.args.hidden=64``), plus ``checkpoint=<path>`` when
`policy.checkpoint` is set. What it returns must follow `DrivingPolicy`: a `torch.nn.Module` whose
``act(obs)`` maps a batch of agent frame stacks to env actions, differentiably (the attack's
gradient runs through it). Set `policy.action_repeat` and `policy.frame_stack` to what it was
trained at (the env follows them) and `policy.scenario_seeds` to its tracks.

    python -m advrl.run +experiment=straight policy=custom policy._target_=advrl.policy.custom.ShippedA2C
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import torch

from advrl.config.checks import ConfigError


@runtime_checkable
class DrivingPolicy(Protocol):
    """What the attack needs of a policy (also an `nn.Module`: its parameters are frozen)."""

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """obs (B, K, 96, 96) float32, the agent's frame stack (oldest first) in the normalised
        gray of `advrl.envs.wrappers` -> (B, 3) env actions (steer in [-1, 1], gas, brake in
        [0, 1]), differentiable in obs."""
        ...


def load_custom_policy(policy_cfg, frame_stack: int, device) -> torch.nn.Module:
    """Instantiate `policy._target_` with `policy.args` (and `checkpoint`), checked against
    `DrivingPolicy` on a blank frame stack; one `ConfigError` line naming the target otherwise."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    target = policy_cfg._target_
    if not target:
        raise ConfigError("policy=custom needs policy._target_: the class or factory of your policy "
                          "(policy._target_=my_pkg.MyPolicy)")
    kwargs = dict(policy_cfg.args)
    if policy_cfg.checkpoint:
        kwargs["checkpoint"] = str(Path(policy_cfg.checkpoint).expanduser())
    try:
        policy = instantiate({"_target_": target, **kwargs})
    except InstantiationException as e:
        cause = e.__cause__ or e
        raise ConfigError(f"policy._target_={target!r} cannot be built: {type(cause).__name__}: "
                          f"{(str(cause).splitlines() or [''])[-1]}") from None
    if not isinstance(policy, torch.nn.Module) or not isinstance(policy, DrivingPolicy):
        raise ConfigError(f"policy._target_={target!r} gave a {type(policy).__name__}, not a driving policy: it "
                          f"must be a torch.nn.Module with act(obs (B, K, 96, 96)) -> (B, 3) env actions "
                          f"(advrl.policy.custom.DrivingPolicy)")
    policy = policy.to(device).eval()
    try:
        with torch.no_grad():
            out = policy.act(torch.zeros(1, frame_stack, 96, 96, device=device))
    except Exception as e:  # the policy's own error, as one line
        raise ConfigError(f"policy._target_={target!r}: act on a (1, {frame_stack}, 96, 96) frame stack failed: "
                          f"{type(e).__name__}: {(str(e).splitlines() or [''])[0]}") from None
    if not isinstance(out, torch.Tensor) or tuple(out.shape) != (1, 3) or not torch.isfinite(out).all():
        shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise ConfigError(f"policy._target_={target!r}: act on a (1, {frame_stack}, 96, 96) frame stack gave "
                          f"{shape}, not (1, 3) finite env actions")
    return policy


class ShippedA2C(torch.nn.Module):
    """The shipped A2C behind the custom-policy interface: an example of `DrivingPolicy`, and the
    check that ``policy=custom`` attacks a policy exactly as ``policy=a2c`` does."""

    def __init__(self, checkpoint: str | None = None):
        from advrl.policy.checkpoint import load_policy
        from advrl.policy.config import ASSET_CHECKPOINT

        super().__init__()
        self.net = load_policy("a2c", checkpoint or ASSET_CHECKPOINT)

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net.act(obs)
