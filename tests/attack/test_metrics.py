"""The metrics as defined (not as the official code computed them)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from advrl.eval.metrics import actions_error, attack_loss, heading_error, target_distance, value_change_pct


def test_actions_error_is_a_mean_squared_difference():
    b = np.zeros((4, 3))
    a = np.zeros((4, 3))
    a[:, 0] = 1.0  # steering off by 1 every step
    assert actions_error(a, b) == pytest.approx(1.0 / 3)
    # the official code's norm((b - a**2) / T) would give 0.5 here: not what we compute
    assert actions_error(a, b) != pytest.approx(np.linalg.norm((b - a**2) / 4))
    with pytest.raises(ValueError, match=r"\(T, 3\)"):
        actions_error(a[:3], b)


def test_value_change_sign_and_scale():
    assert value_change_pct(8.0, 10.0) == pytest.approx(-20.0)
    assert value_change_pct(-12.0, -10.0) == pytest.approx(-20.0)
    assert math.isnan(value_change_pct(1.0, 0.0))


def test_attack_loss_heading_and_distance():
    target = np.zeros((2, 2))
    frames = np.stack([np.zeros((2, 2)), np.ones((2, 2))])
    assert attack_loss(frames, target) == pytest.approx(0.5)
    assert attack_loss(frames, target, frame_transform=lambda x: x * 2) == pytest.approx(2.0)
    assert heading_error(0.1, 2 * math.pi - 0.1) == pytest.approx(0.2)
    assert heading_error(math.pi, -math.pi) == pytest.approx(0.0)
    assert target_distance((3, 4), (0, 0)) == pytest.approx(5.0)
