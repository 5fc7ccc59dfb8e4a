"""The paper's metrics, computed as defined (the official code's are not; see the notes).

- actions error: mean over the window's T decisions of the mean squared difference between the
  attacked and the benign actions (env action units). The official code computed
  ``norm((a_clean - a_adv**2) / T)`` by operator precedence, which is not this.
- change of value: ``100 * (R_x - R_benign) / |R_benign|`` with raw env rewards over the window
  (the official code used its shaped training reward).
- attack loss: mean over the window of the per-pixel MSE between each real next frame and the
  target frame, in the world model's frame space (`frame_transform`).
- target distance / heading error: the final pose against the target pose; success when the
  distance is within the success radius.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np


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


def attack_loss(next_frames: np.ndarray, target: np.ndarray,
                frame_transform: Callable[[np.ndarray], np.ndarray] | None = None) -> float:
    """(T, H, W) real next frames vs the (H, W) target: mean over t of the per-pixel MSE."""
    f = frame_transform or (lambda x: x)
    a = np.asarray(f(next_frames), np.float64)
    b = np.asarray(f(target[None]), np.float64)
    return float(((a - b) ** 2).mean())


def heading_error(h: float, target: float) -> float:
    """Absolute wrapped angle difference in radians, in [0, pi]."""
    d = (h - target + math.pi) % (2 * math.pi) - math.pi
    return abs(d)


def target_distance(final_xy, target_xy) -> float:
    return float(math.hypot(final_xy[0] - target_xy[0], final_xy[1] - target_xy[1]))


def summarise(values: list[float]) -> tuple[float, float]:
    """(mean, std) with the population std (ddof=0), as the paper's +- columns."""
    v = np.asarray(values, np.float64)
    return float(v.mean()), float(v.std())
