"""A deterministic driving script for CarRacing tests and benchmarks.

`mixed_driving(env, seed)` yields actions that exercise what a renderer must get right: the zoom
animation of the first second, calm driving along the track (pure pursuit on
``env.unwrapped.track``), hard steering with full gas (skids and spins, the car leaves the road
onto the grass), hard braking, then seeded random actions. It reads the car's pose from the env
it is given, so two envs on the same seed driven by the same script stay in lockstep.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

# Phases, in steps: (name, length); the last one repeats until the caller stops.
PHASES = (("follow", 260), ("spin", 70), ("brake", 50), ("random", 80), ("follow", 40))
TARGET_SPEED = 35.0  # world units per second while following the track
LOOKAHEAD = 6  # track points ahead of the nearest one (~21 world units)


def follow_track(env, target_speed: float = TARGET_SPEED) -> np.ndarray:
    """One pure-pursuit action (steer, gas, brake) towards the track a few points ahead."""
    u = env.unwrapped
    hull = u.car.hull
    x, y = hull.position
    pts = np.asarray([(p[2], p[3]) for p in u.track])
    nearest = int(np.argmin(np.hypot(pts[:, 0] - x, pts[:, 1] - y)))
    tx, ty = pts[(nearest + LOOKAHEAD) % len(pts)]
    # The car faces its local +y: forward = (-sin a, cos a). A target on the left is a positive
    # error, and a negative steer action turns left.
    fx, fy = -math.sin(hull.angle), math.cos(hull.angle)
    vx, vy = tx - x, ty - y
    err = math.atan2(fx * vy - fy * vx, fx * vx + fy * vy)
    steer = float(np.clip(-2.0 * err, -1.0, 1.0))
    speed = math.hypot(*hull.linearVelocity)
    gas = 0.5 if speed < target_speed else 0.0
    brake = 0.3 if speed > 1.3 * target_speed else 0.0
    return np.array([steer, gas, brake], dtype=np.float32)


def mixed_driving(env, seed: int) -> Iterator[np.ndarray]:
    """Endless actions for `env` (reset by the caller): follow, spin, brake, random, follow, ..."""
    rng = np.random.default_rng(seed)
    spin_dir = 1.0 if rng.random() < 0.5 else -1.0
    while True:
        for name, length in PHASES:
            for _ in range(length):
                if name == "follow":
                    yield follow_track(env)
                elif name == "spin":
                    yield np.array([spin_dir, 1.0, 0.0], dtype=np.float32)
                elif name == "brake":
                    yield np.array([0.0, 0.0, 0.8], dtype=np.float32)
                else:
                    yield np.array(
                        [rng.uniform(-1, 1), rng.uniform(0, 1), rng.uniform(0, 0.3)], dtype=np.float32
                    )
