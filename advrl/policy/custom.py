"""Your own policy from the command line: ``policy=custom policy._target_=my_pkg.MyPolicy``.

`policy._target_` names a class or factory (imported, then called by Hydra's `instantiate`) with
the keyword arguments `policy.args` (``+policy.args.hidden=64``), plus ``checkpoint=<path>`` when
`policy.checkpoint` is set. What it returns must follow `DrivingPolicy`: a `torch.nn.Module` whose
``act(obs)`` maps a batch of agent frame stacks to env actions, differentiably for
attack.mode=closed_loop and imagination (their gradient runs through it). attack.mode=search
needs only act's answers: it attacks a black-box policy, one whose act is not differentiable or
computed outside torch (`ActPolicy` wraps a plain function), and needs no world model. Every call
is checked: an error of its own, an answer that is not (B, 3) finite env actions in range, or
actions without a gradient where the attack asks for one end in one line naming the policy
(`PolicyError`). Set `policy.action_repeat` and
`policy.frame_stack` to what it was trained at (the env follows them) and `policy.scenario_seeds`
to its tracks.

    python -m advrl.run +experiment=straight policy=custom policy._target_=advrl.policy.custom.ShippedA2C
"""

from __future__ import annotations

import hashlib
import inspect
from pathlib import Path
from typing import Protocol, runtime_checkable

import torch

from advrl.config.checks import ConfigError


@runtime_checkable
class DrivingPolicy(Protocol):
    """What the attack needs of a policy (also an `nn.Module`: its parameters, if any, are frozen)."""

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """obs (B, K, 96, 96) float32, the agent's frame stack (oldest first) in the normalised
        gray of `advrl.envs.wrappers` -> (B, 3) env actions (steer in [-1, 1], gas, brake in
        [0, 1]), differentiable in obs for attack.mode=closed_loop and imagination (attack.mode=search
        uses the answers only)."""
        ...


class ActPolicy(torch.nn.Module):
    """A black-box policy given as a plain function ``act(obs (B, K, 96, 96)) -> (B, 3)`` env
    actions (torch tensors; its inside may be anything: numpy, another framework, a remote
    agent), as a `DrivingPolicy` that attack.mode=search attacks. The function's qualified name and
    the digest of its source are the policy's settings, so that two functions are two policies
    (the scenario cache is kept per policy)."""

    def __init__(self, act):
        super().__init__()
        if not callable(act):
            raise ConfigError(f"ActPolicy(act): a {type(act).__name__}, not a function act(obs) -> (B, 3) env actions")
        self._act = act
        self.function = f"{getattr(act, '__module__', None)}.{getattr(act, '__qualname__', type(act).__qualname__)}"
        try:
            source = inspect.getsource(act)
        except (OSError, TypeError):  # defined at a prompt, or a callable object
            source = None
        self.function_sha256 = None if source is None else hashlib.sha256(source.encode()).hexdigest()

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self._act(obs)


def load_custom_policy(policy_cfg, frame_stack: int, device) -> torch.nn.Module:
    """Instantiate `policy._target_` with `policy.args` (and `checkpoint`), checked against
    `DrivingPolicy` on blank frame stacks (one, and a batch of two); one `ConfigError` line naming
    the target otherwise. Its ``act`` is checked on every call from then on (`checked_act`)."""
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
    # every call checked, the attack's included (an instance attribute: the weights' names and so
    # the policy's scenario cache stay the class's own)
    policy.act = checked_act(policy.act, target)
    with torch.no_grad():
        for batch in (1, 2):  # a blank frame stack alone and in a batch (an answer must have a row per stack)
            policy.act(torch.zeros(batch, frame_stack, 96, 96, device=device))
    return policy


class PolicyError(ConfigError):
    """A custom policy's ``act`` failed or did not give env actions (one line naming the policy)."""


# env actions: steer in [-1, 1], gas and brake in [0, 1]
ACTION_LOW = (-1.0, 0.0, 0.0)
ACTION_HIGH = (1.0, 1.0, 1.0)
ACTION_NAMES = ("steer", "gas", "brake")


def action_problem(out, batch: int) -> str | None:
    """Why `out` is not a batch of `batch` env actions ((batch, 3), finite, in range), or None."""
    if not isinstance(out, torch.Tensor):
        return f"gave a {type(out).__name__}, not a tensor of ({batch}, 3) env actions"
    if tuple(out.shape) != (batch, 3):
        return f"gave {tuple(out.shape)}, not ({batch}, 3) env actions (a row per frame stack)"
    low, high = (torch.tensor(b, dtype=out.dtype, device=out.device) for b in (ACTION_LOW, ACTION_HIGH))
    a = out.detach()
    if bool(((a >= low) & (a <= high)).all()):  # NaN fails both comparisons
        return None
    row, col = (int(i) for i in torch.nonzero(~((a >= low) & (a <= high)))[0])
    value = float(a[row, col])
    if not torch.isfinite(a[row, col]):
        return f"gave non-finite actions ({ACTION_NAMES[col]}={value} in row {row})"
    return (f"gave actions out of range ({ACTION_NAMES[col]}={value:.4g} in row {row}): allowed steer in [-1, 1], "
            f"gas and brake in [0, 1]")


def checked_act(act, target: str):
    """`act` (a custom policy's) with its answer checked on every call: a `PolicyError` line
    naming `target` when it raises, gives anything but (B, 3) finite env actions in range for
    obs (B, K, 96, 96), or, asked for a gradient (obs requiring one), gives actions without."""

    def act_checked(obs: torch.Tensor) -> torch.Tensor:
        where = f"policy._target_={target!r}: act on a {tuple(obs.shape)} frame stack"
        try:
            out = act(obs)
        except Exception as e:  # the policy's own error, as one line (its traceback kept as the cause)
            raise PolicyError(f"{where} failed: {type(e).__name__}: {(str(e).splitlines() or [''])[0]}") from e
        problem = action_problem(out, int(obs.shape[0]))
        if problem is not None:
            raise PolicyError(f"{where} {problem}")
        if torch.is_grad_enabled() and obs.requires_grad and not out.requires_grad:
            raise PolicyError(f"{where} {NOT_DIFFERENTIABLE}")
        return out

    return act_checked


NOT_DIFFERENTIABLE = ("gave actions without a gradient to the frame stack: attack.mode=closed_loop and imagination "
                      "differentiate the attack through the policy, so act(obs) must be differentiable in obs; "
                      "attack.mode=search attacks a policy that is not (it needs act's answers only)")


def check_differentiable(policy: torch.nn.Module, target: str, frame_stack: int, device) -> None:
    """The attack's gradient reaches the frame stack through `policy.act` (its weights frozen):
    else one `PolicyError` line naming `target`."""
    obs = torch.zeros(2, frame_stack, 96, 96, device=device, requires_grad=True)
    with torch.enable_grad():
        out = policy.act(obs)
        if not out.requires_grad or torch.autograd.grad(out.sum(), obs, allow_unused=True)[0] is None:
            raise PolicyError(f"policy._target_={target!r}: act on a {tuple(obs.shape)} frame stack "
                              f"{NOT_DIFFERENTIABLE}")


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
