"""Simulated seconds and decisions.

A patch beside the road is in view for a stretch of simulated time, whatever the policy's
decision rate, so the attack's horizon (`attack.horizon_s`), its start conditions
(`attack.eot.start_shift_s`, `attack.eot.start_noise_s`) and the scenario's view window
(`scenario.view_seconds`) are set in simulated seconds. The simulator steps in decisions of
``action_repeat`` physics frames at `FPS` frames a second: one decision is action_repeat / 50 s.
"""

from __future__ import annotations

import math

FPS = 50  # physics frames a simulated second (CarRacing's; advrl.world_model.dynamics.FPS)

# the defaults, in simulated seconds (our agent at action repeat 2: T 25, a start shift of 1
# decision, the start noise over 10 decisions)
HORIZON_S = 1.0
START_SHIFT_S = 0.04
START_NOISE_S = 0.4

# a half that decimal notation writes exactly (0.3 s at repeat 2: 7.5 decisions) may reach the
# rounding a hair below it in binary floating point: it still rounds up
_HALF_TOLERANCE = 1e-9


def decisions(seconds: float, action_repeat: int) -> int:
    """The whole number of decisions nearest to `seconds` simulated seconds at `action_repeat`
    (halves round up): seconds * 50 / action_repeat; 1.0 s is 25 decisions at repeat 2, 6 at 8 (6.25)."""
    return math.floor(float(seconds) * FPS / int(action_repeat) + 0.5 + _HALF_TOLERANCE)


def seconds_of(n: int, action_repeat: int) -> float:
    """The simulated seconds `n` decisions at `action_repeat` last: n * action_repeat / 50."""
    return int(n) * int(action_repeat) / FPS
