"""policy=custom: the policy's act is checked on every call, not only on the blank frame stack it
is loaded with: NaN actions on real frames, one answer for any batch, actions out of range, an
exception of its own and actions without a gradient each end in one line naming the policy."""

from __future__ import annotations

import pytest
import torch

from advrl.config.schema import ConfigError
from advrl.policy.custom import PolicyError


class Steer(torch.nn.Module):
    """A differentiable stand-in: steers by the frames' mean gray, half gas, no brake."""

    def act(self, obs):
        m = obs.mean(dim=(1, 2, 3))
        return torch.stack([torch.tanh(m), torch.sigmoid(m), torch.zeros_like(m)], dim=1)


class NanOnRealFrames(Steer):
    def act(self, obs):
        a = super().act(obs)
        return a * float("nan") if bool((obs != 0).any()) else a


class OneAnswer(Steer):
    def act(self, obs):
        return super().act(obs[:1])  # (1, 3) whatever the batch


class OutOfRange(Steer):
    def act(self, obs):  # steer 1 on blank frames (in range), beyond 1 on real ones
        a = super().act(obs)
        return torch.cat([1 + (obs != 0).flatten(1).any(1, keepdim=True).float(), a[:, 1:]], dim=1)


class RaisesOnRealFrames(Steer):
    def act(self, obs):
        if bool((obs != 0).any()):
            raise ValueError("my policy's own error\nits second line")
        return super().act(obs)


class NotDifferentiable(Steer):
    def act(self, obs):
        return torch.from_numpy(super().act(obs).detach().numpy())


def load(typed_cfg, cls):
    from advrl.attack.setup import load_policy

    cfg = typed_cfg(["+experiment=straight", "policy=custom", f"policy._target_={__name__}.{cls.__name__}"])
    return load_policy(cfg, "cpu")[0]


def target(cls) -> str:
    return f"policy._target_='{__name__}.{cls.__name__}'"


def one_line(e) -> str:
    msg = str(e.value)
    assert "\n" not in msg, msg
    return msg


REAL = torch.rand(3, 4, 96, 96, generator=torch.Generator().manual_seed(0)) * 2 - 1  # three real-looking stacks


def test_a_sound_custom_policy_passes_every_check(typed_cfg):
    policy = load(typed_cfg, Steer)
    a = policy.act(REAL.clone().requires_grad_(True))
    assert a.shape == (3, 3) and a.requires_grad


@pytest.mark.parametrize("cls, words", [
    (NanOnRealFrames, "act on a (3, 4, 96, 96) frame stack gave non-finite actions (steer=nan in row 0)"),
    (RaisesOnRealFrames, "act on a (3, 4, 96, 96) frame stack failed: ValueError: my policy's own error"),
    (OutOfRange, "act on a (3, 4, 96, 96) frame stack gave actions out of range (steer=2 in row 0): allowed steer in "
                 "[-1, 1], gas and brake in [0, 1]"),
])
def test_a_failure_on_real_frames_is_one_line_naming_the_policy(typed_cfg, cls, words):
    policy = load(typed_cfg, cls)  # the blank frame stacks it is loaded with pass
    with pytest.raises(PolicyError) as e:
        policy.act(REAL)
    assert one_line(e) == f"{target(cls)}: {words}"


@pytest.mark.parametrize("cls, words", [
    (OneAnswer, "act on a (2, 4, 96, 96) frame stack gave (1, 3), not (2, 3) env actions (a row per frame stack)"),
    (NotDifferentiable, "act on a (2, 4, 96, 96) frame stack gave actions without a gradient to the frame stack: "
                        "attack.mode=closed_loop and imagination differentiate the attack through the policy, so "
                        "act(obs) must be differentiable in obs; attack.mode=search attacks a policy that is not (it "
                        "needs act's answers only)"),
])
def test_what_the_blank_frames_show_is_refused_when_the_policy_is_loaded(typed_cfg, cls, words):
    with pytest.raises(ConfigError) as e:
        load(typed_cfg, cls)
    assert one_line(e) == f"{target(cls)}: {words}"


def test_the_attack_ends_in_one_line_when_the_policy_fails_on_real_frames(tmp_path):
    """The scenario finder drives the policy on real frames: its NaN actions end the run in one line."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from tests.conftest import REPO
    from tests.reliability.helpers import ENV

    env = {**ENV, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), ENV.get("PYTHONPATH", "")])}
    p = subprocess.run([sys.executable, "-m", "advrl.run", "+experiment=straight", "policy=custom",
                        f"policy._target_={__name__}.NanOnRealFrames", f"scenario.cache_dir={tmp_path / 'cache'}",
                        f"hydra.run.dir={tmp_path / 'run'}"], cwd=REPO, env=env, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 2, p.stderr[-3000:]
    assert "Traceback" not in p.stderr, p.stderr[-3000:]
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith(f"advrl: error: {target(NanOnRealFrames)}: act on a (1, 4, 96, 96) frame stack gave "
                           f"non-finite actions"), p.stderr[-3000:]
