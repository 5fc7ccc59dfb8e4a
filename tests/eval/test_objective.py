"""The attack's two objectives against hand computations, and their one home."""

from __future__ import annotations

import pytest
import torch

from advrl.eval.objective import OBJECTIVES, frame_loss, state_loss


def test_frame_loss_is_eq5_mean_squared_error_over_the_window():
    target = torch.tensor([[0.0, 1.0], [2.0, -1.0]])
    nxt = torch.stack([target, target + 1.0, torch.tensor([[1.0, 1.0], [0.0, 0.0]])])
    # per frame: 0, 1, (1 + 0 + 4 + 1) / 4 = 1.5 -> mean over t = 2.5 / 3
    assert float(frame_loss(nxt, target)) == pytest.approx(2.5 / 3, rel=1e-7)
    grad = torch.zeros(1, 2, 2, requires_grad=True)
    frame_loss(grad + target, target).backward()
    assert torch.equal(grad.grad, torch.zeros(1, 2, 2))  # zero at the target itself


def test_state_loss_is_the_mean_squared_distance_after_each_decision():
    # the target path's row 0 is the window start (no decision yet): it is not compared
    path = torch.tensor([[9.0, 9.0, 0.0], [0.0, 0.0, 0.1], [1.0, 0.0, 0.2], [1.0, 1.0, 0.3]])
    xy = torch.tensor([[3.0, 4.0], [1.0, 0.0], [0.0, 1.0]])  # squared distances 25, 0, 1
    assert float(state_loss(xy, path)) == pytest.approx(26.0 / 3, rel=1e-7)
    assert float(state_loss(path[1:, :2], path)) == 0.0


def test_the_attack_and_its_evaluation_use_these():
    import advrl.attack.closed_loop as cl
    import advrl.attack.optimise as opt
    import advrl.eval.patch_eval as pe

    assert opt.frame_loss is frame_loss and opt.state_loss is state_loss and opt.OBJECTIVES is OBJECTIVES
    assert cl.frame_loss is frame_loss and cl.state_loss is state_loss
    assert pe.frame_loss is frame_loss and pe.state_loss is state_loss
    assert OBJECTIVES == ("frame", "state", "untargeted")
