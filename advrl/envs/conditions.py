"""The condition model: the ways the world a patch lies in can differ from the nominal window the
paper attacks (`advrl.attack.eot` trains over them, `advrl.attack.robust` judges on them).

A `Condition` is one such world:

- **placement**: Phi shifted along and across the road (its own edges: corner 3 -> 0 runs along
  it, 0 -> 1 across) and rotated about its centre (`moved_phi`). The shift is continuous, so it
  also draws the warp's sub-pixel phase (a pixel is about 0.6 world units at full zoom): the
  renderer's resampling varies with it.
- **start state** (`StartVariant`): the window entered up to ``start_shift`` decisions earlier or
  later, from the benign policy's actions with noise on their steering and gas over the
  ``start_noise_s`` simulated seconds before the start (in whole decisions at the action repeat:
  `advrl.config.seconds`), so the car's speed, heading and lateral offset differ as they would on
  another lap.
- **appearance**: the patch's luminance scaled by a gain and shifted by an offset (`appearance`:
  printing and lighting), on top of the renderer's own pixel formation (quantised, darkened,
  area-averaged: `advrl.geometry.patch`), which every condition's frames are made with.

`NOMINAL` is the paper's own condition (the scenario's start and Phi, the patch as optimised);
`ConditionSampler` draws conditions uniformly within attack.eot's ranges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from advrl.envs.window import EpisodeEnded
from advrl.geometry.gray import GRAY_HI, GRAY_LO, GRAY_SCALE


def phi_axes(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Phi's unit directions (along the road: corner 3 -> 0; across it: 0 -> 1)."""
    phi = np.asarray(phi, dtype=np.float64)
    along = (phi[0] - phi[3]) / np.linalg.norm(phi[0] - phi[3])
    across = (phi[1] - phi[0]) / np.linalg.norm(phi[1] - phi[0])
    return along, across


def moved_phi(phi: np.ndarray, along: float = 0.0, across: float = 0.0, rotation: float = 0.0) -> np.ndarray:
    """Phi (4, 2) rotated by ``rotation`` degrees about its centre, then shifted by ``along`` and
    ``across`` world units along its own edges: (4, 2) float64."""
    phi = np.asarray(phi, dtype=np.float64)
    u, v = phi_axes(phi)
    r = np.deg2rad(float(rotation))
    rot = np.array([[np.cos(r), -np.sin(r)], [np.sin(r), np.cos(r)]])
    centre = phi.mean(axis=0)
    return (phi - centre) @ rot.T + centre + float(along) * u + float(across) * v


def appearance(patch: torch.Tensor, gain: float = 1.0, offset: float = 0.0) -> torch.Tensor:
    """The patch as printed and lit: its luminance (normalised gray + 1) times ``gain``, plus
    ``offset`` gray levels, kept in the renderer's range. Differentiable."""
    if gain == 1.0 and offset == 0.0:
        return patch
    return torch.clamp((patch + 1.0) * float(gain) - 1.0 + float(offset) / GRAY_SCALE, GRAY_LO, GRAY_HI)


@dataclass(frozen=True)
class StartVariant:
    """Where the window is entered from: the scenario's start moved by ``shift`` decisions, the
    benign actions before it with noise of seed ``noise_seed`` (None: none)."""

    shift: int = 0
    noise_seed: int | None = None

    @property
    def nominal(self) -> bool:
        return self.shift == 0 and self.noise_seed is None

    def start_actions(self, scn, noise: float, noise_decisions: int) -> np.ndarray:
        """(start + shift, 3) the actions from reset to this start, the steering and gas of the last
        `noise_decisions` of them with noise of std `noise`."""
        recorded = np.concatenate([np.asarray(scn.start_actions, np.float32).reshape(-1, 3),
                                   np.asarray(scn.benign_actions, np.float32).reshape(-1, 3)])
        n = int(scn.start) + int(self.shift)
        if not 0 <= n <= len(recorded):
            raise EpisodeEnded(f"a start {self.shift:+d} decisions from decision {scn.start} is outside the episode")
        actions = recorded[:n].copy()
        if self.noise_seed is not None and noise > 0 and n and noise_decisions > 0:
            m = min(int(noise_decisions), n)
            actions[-m:, :2] += np.random.default_rng(self.noise_seed).normal(0.0, noise, (m, 2)).astype(np.float32)
            actions[:, 0] = np.clip(actions[:, 0], -1.0, 1.0)
            actions[:, 1:] = np.clip(actions[:, 1:], 0.0, 1.0)
        return actions


@dataclass(frozen=True)
class Condition:
    """One condition: a start, Phi moved (world units, degrees), the patch's gain and offset
    (gray levels)."""

    start: StartVariant = StartVariant()
    along: float = 0.0
    across: float = 0.0
    rotation: float = 0.0
    gain: float = 1.0
    offset: float = 0.0

    def phi(self, phi0: np.ndarray) -> np.ndarray:
        return moved_phi(phi0, self.along, self.across, self.rotation)

    def appear(self, patch: torch.Tensor) -> torch.Tensor:
        return appearance(patch, self.gain, self.offset)

    def as_dict(self) -> dict:
        return {"shift": self.start.shift, "noise_seed": self.start.noise_seed, "along": self.along,
                "across": self.across, "rotation": self.rotation, "gain": self.gain, "offset": self.offset}


NOMINAL = Condition()


class ConditionSampler:
    """Draws conditions uniformly within attack.eot's ranges (`EotConfig`)."""

    def __init__(self, eot):
        self.eot = eot

    def start(self, rng: np.random.Generator) -> StartVariant:
        if self.eot.start_shift is None:  # set from start_shift_s by the validated Config
            raise ValueError("attack.eot.start_shift is null: give the EotConfig of a validated Config "
                             "(its start_shift_s resolved to decisions at env.action_repeat) or set start_shift")
        s = int(self.eot.start_shift)
        return StartVariant(int(rng.integers(-s, s + 1)), int(rng.integers(2**31)))

    def condition(self, rng: np.random.Generator, start: StartVariant) -> Condition:
        e = self.eot
        u = rng.uniform(-1.0, 1.0, 5)
        return Condition(start, along=float(u[0] * e.along), across=float(u[1] * e.across),
                         rotation=float(u[2] * e.rotation), gain=float(1.0 + u[3] * e.gain),
                         offset=float(u[4] * e.offset))
