"""The attack's objectives (`attack.objective`), the one definition each of them has.

- ``frame`` (the paper's Eq. 5): ``L = 1/T sum_t MSE(f_hat(o_t, a_t), o_target)``, the world
  model's predicted next frames against the target frame, both at the world model's resolution
  (`frame_loss`). The same function measures the real next frames of a rollout against the
  target (`advrl.eval.patch_eval.real_frame_loss`: the ``attack_loss`` of the metrics).
- ``state`` (ours): ``L = 1/T sum_t || xy_{t+1} - xy*_{t+1} ||^2``, the car's position after each
  decision against the target path's, in world units^2 (`state_loss`).
- ``untargeted``: ``L = -1/T sum_t || xy_{t+1} - xy^b_{t+1} ||^2``, minus the state objective
  against the benign path: the car driven as far from where it would have gone as the patch can,
  anywhere (`untargeted_loss`).

Only torch is imported here: the evaluation (`advrl.eval.patch_eval`: the physical judge) and,
above it, the attack's optimisers (`advrl.attack.closed_loop`, `advrl.attack.optimise`) use these.
"""

from __future__ import annotations

import torch

OBJECTIVES = ("frame", "state", "untargeted")


def frame_loss(next_frames: torch.Tensor, target_frame: torch.Tensor) -> torch.Tensor:
    """Eq. 5: next frames (T, res, res) against the target frame (res, res) -> the mean over t of
    the per-pixel mean squared error (a scalar tensor)."""
    return ((next_frames - target_frame[None]) ** 2).mean()


def state_loss(xy: torch.Tensor, target_path: torch.Tensor) -> torch.Tensor:
    """xy (T, 2) car positions after each decision, target_path (T + 1, >=2) the target path's
    poses from the window start -> the mean squared distance (a scalar tensor)."""
    return ((xy - target_path[1:, :2]) ** 2).sum(-1).mean()


def untargeted_loss(xy: torch.Tensor, benign_path: torch.Tensor) -> torch.Tensor:
    """xy (T, 2) car positions after each decision, benign_path (T + 1, >=2) the benign path's
    poses from the window start -> minus their mean squared distance (a scalar tensor: lower is
    farther from the benign path)."""
    return -state_loss(xy, benign_path)
