"""The paper's (and its PPO's) grayscale normalisation of the agent's frames: g = luma / GRAY_SCALE - 1,
luma = rgb . GRAY_WEIGHTS, so g lies in [GRAY_LO, GRAY_HI].

Only numpy is imported here: the env's observation wrapper (`advrl.envs.wrappers`), the patch's
pixel formation (`advrl.geometry.patch`) and the world model's frames all use these.
"""

from __future__ import annotations

import numpy as np

GRAY_WEIGHTS = np.array([0.299, 0.587, 0.114], dtype=np.float32)
GRAY_SCALE = 128.0  # luma levels per unit of normalised gray
GRAY_LO = -1.0
GRAY_HI = 255.0 * float(GRAY_WEIGHTS.sum()) / GRAY_SCALE - 1.0  # 0.99219 (weights sum to 1.0)


def rgb_to_gray(rgb: np.ndarray) -> np.ndarray:
    """(..., H, W, 3) uint8 RGB -> (..., H, W) float32 in [GRAY_LO, GRAY_HI] (paper normalisation)."""
    return (rgb.astype(np.float32) @ GRAY_WEIGHTS) / GRAY_SCALE - 1.0


def gray_to_uint8(gray: np.ndarray) -> np.ndarray:
    """Normalised gray -> uint8 luma (compact storage; `uint8_to_gray` inverts it to within 1/256)."""
    return np.clip(np.rint((np.asarray(gray, dtype=np.float32) + 1.0) * GRAY_SCALE), 0, 255).astype(np.uint8)


def uint8_to_gray(luma: np.ndarray) -> np.ndarray:
    """uint8 luma -> normalised gray float32."""
    return luma.astype(np.float32) / GRAY_SCALE - 1.0
