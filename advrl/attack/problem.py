"""The protocol every attack method's problem follows: what the optimiser (`advrl.attack.optimise.
optimise_patch`) minimises, one iteration at a time, whatever the method.

- the nominal closed loop (Alg. 1, attack.mode=closed_loop): `advrl.attack.optimise.AttackProblem`,
  the one conditions pass (`advrl.attack.closed_loop`) at K = 1;
- attack.eot: `advrl.attack.eot.EotProblem`, the same pass over K drawn conditions;
- the unrolled model (attack.mode=imagination): `advrl.attack.unrolled.UnrolledProblem` (through
  the differentiable renderer), or with attack.imagination=vae `advrl.attack.optimise.LossProblem`
  around `imagination_loss`;
- the digital upper bound (attack.mode=digital): `advrl.attack.digital.DigitalProblem`, the
  nominal pass with a patch per decision (T, 1, h, w).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch


@dataclass
class IterationRecord:
    loss: float
    actions: np.ndarray           # (n, 3) the actions of the iteration's rollout (n < T: its episode ended)
    # the iteration's rollouts whose episode ended inside the window: {reason: count} (`END_REASONS`)
    episodes_ended: dict = field(default_factory=dict)


class OnNominal:
    """A problem built on the nominal problem ``base`` (a dataclass field): what it does not hold
    itself (T, eps, policy, the window, ...) is the nominal problem's."""

    def __getattr__(self, name):
        # reached only for a name the problem lacks; its own fields are not forwarded (a copy or an
        # unpickled problem asks for them before they are set: no recursion through `base`)
        if name.startswith("__") or name in getattr(type(self), "__dataclass_fields__", {}):
            raise AttributeError(name)
        return getattr(self.base, name)


class Problem(Protocol):
    """One attack method's problem, as the optimiser uses it."""

    mode: str     # the method (attack.mode), as the progress bar names it
    eps: float    # the patch's box: |delta| <= eps

    def loss(self, patch: torch.Tensor, it: int) -> tuple[torch.Tensor, IterationRecord]:
        """Iteration `it`'s loss of `patch` (1, 1, h, w) (a scalar tensor with its graph to the
        patch) and the iteration's record."""
        ...
