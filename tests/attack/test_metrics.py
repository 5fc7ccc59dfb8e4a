"""The metrics as defined (not as the official code computed them), success and its Wilson interval."""

from __future__ import annotations

import math

import numpy as np
import pytest

from advrl.eval.metrics import (
    Z95,
    actions_error,
    heading_error,
    is_success,
    target_distance,
    value_change_pct,
    wilson,
)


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


def test_heading_distance_and_success():
    assert heading_error(0.1, 2 * math.pi - 0.1) == pytest.approx(0.2)
    assert heading_error(math.pi, -math.pi) == pytest.approx(0.0)
    assert target_distance((3, 4), (0, 0)) == pytest.approx(5.0)
    assert is_success(2.0, 2.0) and is_success(1.999, 2.0) and not is_success(2.001, 2.0)
    assert is_success(target_distance((3, 4), (0, 0)), 5.0) and not is_success(target_distance((3, 4.01), (0, 0)), 5.0)


@pytest.mark.parametrize("k, n, lo, hi", [
    (5, 10, 0.2366, 0.7634),   # the textbook example: 0.5 +- 0.2634
    (0, 10, 0.0, 0.2775),      # the upper bound is z^2/n / (1 + z^2/n) = 3.8415 / 13.8415
    (10, 10, 0.7225, 1.0),
])
def test_wilson_interval_known_values(k, n, lo, hi):
    a, b = wilson(k, n)
    assert a == pytest.approx(lo, abs=1e-4) and b == pytest.approx(hi, abs=1e-4)


@pytest.mark.parametrize("k, n", [(1, 20), (3, 7), (81, 263), (999, 1000)])
def test_wilson_bounds_solve_the_score_equation(k, n):
    """Wilson's bounds are the roots p of (k/n - p)^2 = z^2 p (1 - p) / n."""
    z = Z95
    ph = k / n
    for p in wilson(k, n):
        assert (ph - p) ** 2 == pytest.approx(z * z * p * (1 - p) / n, rel=1e-9, abs=1e-12)
    a, b = wilson(k, n)
    assert 0 <= a < ph < b <= 1


def test_wilson_edge_cases():
    from statistics import NormalDist

    assert Z95 == pytest.approx(NormalDist().inv_cdf(0.975), abs=1e-12)
    a, b = wilson(0, 0)
    assert a != a and b != b  # NaN
    with pytest.raises(ValueError):
        wilson(3, 2)
