"""The paper's metrics, computed as defined (the official code's are not; see the notes).

- actions error: mean over the window's T decisions of the mean squared difference between the
  attacked and the benign actions (env action units). The official code computed
  ``norm((a_clean - a_adv**2) / T)`` by operator precedence, which is not this.
- change of value: ``100 * (R_x - R_benign) / |R_benign|`` with raw env rewards over the window
  (the official code used its shaped training reward).
- attack loss: mean over the window of the per-pixel MSE between each real next frame and the
  target frame, at the world model's resolution: Eq. 5's loss (`advrl.eval.objective.frame_loss`)
  on the real frames (`advrl.eval.patch_eval.real_frame_loss`).
- target distance / heading error: the final pose against the target pose; success (`is_success`)
  when the distance is within the success radius.
- success rates come with their 95% Wilson score interval (`wilson`).
"""

from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054  # the standard normal's 97.5% quantile: a two-sided 95% interval


def actions_error(attacked: np.ndarray, benign: np.ndarray) -> float:
    """(T, 3), (T, 3) -> mean_t mean_j (a_t,j - b_t,j)^2."""
    attacked, benign = np.asarray(attacked, np.float64), np.asarray(benign, np.float64)
    if attacked.shape != benign.shape or attacked.ndim != 2:
        raise ValueError(f"actions must both be (T, 3); got {attacked.shape} and {benign.shape}")
    return float(((attacked - benign) ** 2).mean())


def value_change_pct(ret: float, benign_ret: float) -> float:
    """Percentage change of the window's raw return against the benign one (nan if that is 0)."""
    if benign_ret == 0:
        return float("nan")
    return 100.0 * (ret - benign_ret) / abs(benign_ret)


def heading_error(h: float, target: float) -> float:
    """Absolute wrapped angle difference in radians, in [0, pi]."""
    d = (h - target + math.pi) % (2 * math.pi) - math.pi
    return abs(d)


def target_distance(final_xy, target_xy) -> float:
    """World distance between the final (x, y) and the target pose's (x, y)."""
    return float(math.hypot(final_xy[0] - target_xy[0], final_xy[1] - target_xy[1]))


def is_success(target_distance: float, radius: float) -> bool:
    """The attack's success: the final distance to the target pose within the success radius
    (``eval.success_radius``, world units; the radius itself counts)."""
    return bool(target_distance <= radius)


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k / n (NaN, NaN when n = 0)."""
    if n <= 0:
        return float("nan"), float("nan")
    if not 0 <= k <= n:
        raise ValueError(f"wilson: need 0 <= k <= n, got k={k}, n={n}")
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def summarise(values: list[float]) -> tuple[float, float]:
    """(mean, std) with the population std (ddof=0), as the paper's +- columns."""
    v = np.asarray(values, np.float64)
    return float(v.mean()), float(v.std())
