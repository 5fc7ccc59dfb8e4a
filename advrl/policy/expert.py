"""A privileged expert driver: pure pursuit on the track's centre line, with speed control.

It reads what no image policy can see: the track waypoints ``env.unwrapped.track`` (a list of
(alpha, beta, x, y), the car starting at track[0] and driving in increasing index order) and the
car's true `CarState`. It is the teacher for behaviour cloning (`advrl.policy.bc`).

Steering (pure pursuit): find the waypoint nearest to the car, walk ahead along the centre line
by a lookahead distance ``L = lookahead + lookahead_per_speed * speed`` to a target point, express
it in the car frame (angle ``alpha`` off the heading), and steer the front wheels towards the
circle through the car and the target: ``delta = atan(2 * wheelbase * sin(alpha) / L)``. The env's
steering action is a wheel-angle target with a 0.4 rad stop, so ``steer = steer_gain * delta / 0.4``.

Speed: each waypoint ahead has a curvature kappa (change of track direction per world unit,
smoothed); it allows ``v = sqrt(a_lat / kappa)`` there, and braking at ``a_brake`` from here to
there allows ``sqrt(v**2 + 2 * a_brake * s)`` now, s the distance along the track. The target speed
is the smallest of these within ``preview`` world units (and ``v_max``); gas below it, brake above.

Conventions (gymnasium's CarRacing): hull angle 0 faces +y; forward = (-sin h, cos h), right =
(cos h, sin h); a positive steering action turns right.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WHEELBASE = 162 * 0.02  # front to rear axle, world units (car_dynamics.WHEELPOS * SIZE)
MAX_WHEEL_ANGLE = 0.4  # rad, the steering joint's stop


@dataclass
class ExpertParams:
    # Defaults from a small random search on seeds 20000-20019 (not the evaluation seeds).
    lookahead: float = 8.0  # world units
    lookahead_per_speed: float = 0.28  # extra lookahead per unit of speed (s)
    steer_gain: float = 0.72
    v_max: float = 120.0  # target speed on straights (world units / s)
    v_min: float = 25.0  # never ask for less
    a_lat: float = 250.0  # lateral acceleration allowed in turns (world units / s^2)
    a_brake: float = 100.0  # deceleration assumed when planning to brake
    preview: float = 120.0  # world units of track ahead that limit the speed
    smooth: int = 2  # curvature smoothing half-window (waypoints)
    brake_margin: float = 4.0  # brake when the speed exceeds the target by this much
    brake: float = 0.8  # < 0.9 so the wheels do not lock
    max_gas: float = 0.3  # more spins the rear wheels and the car slides out in turns
    gas_steer_cut: float = 0.0  # gas *= 1 - gas_steer_cut * |steer| (less wheel spin when turning)


class PurePursuitExpert:
    """Privileged controller; ``act(env)`` -> env action (steer, gas, brake) as float32 (3,)."""

    def __init__(self, params: ExpertParams | None = None):
        self.p = params or ExpertParams()
        self._track_id = None
        self._last_idx = 0

    # --- track geometry (cached per track) -------------------------------------------------------
    def _prepare(self, track) -> None:
        pts = np.asarray([(t[2], t[3]) for t in track], dtype=np.float64)
        seg = np.roll(pts, -1, axis=0) - pts
        self.pts = pts
        self.seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self.direction = np.arctan2(seg[:, 1], seg[:, 0])  # heading of segment i -> i+1
        turn = np.abs(np.angle(np.exp(1j * (self.direction - np.roll(self.direction, 1)))))
        kappa = turn / np.maximum(0.5 * (self.seg_len + np.roll(self.seg_len, 1)), 1e-6)
        k = self.p.smooth
        self.kappa = np.mean([np.roll(kappa, s) for s in range(-k, k + 1)], axis=0)
        self.cum = np.concatenate([[0.0], np.cumsum(np.tile(self.seg_len, 2))])  # two laps
        self._track_id = id(track)
        self._last_idx = 0

    def _nearest(self, pos: np.ndarray) -> int:
        """Nearest waypoint, searched in a window ahead of the last one (the track may cross near itself)."""
        n = len(self.pts)
        window = (self._last_idx + np.arange(-5, 40)) % n
        d = np.sum((self.pts[window] - pos) ** 2, axis=1)
        idx = int(window[int(np.argmin(d))])
        if d.min() > 30.0**2:  # lost (far off the road): global search
            idx = int(np.argmin(np.sum((self.pts - pos) ** 2, axis=1)))
        self._last_idx = idx
        return idx

    def _walk(self, idx: int, dist: float) -> int:
        """The waypoint index about `dist` world units ahead of waypoint `idx`."""
        n = len(self.pts)
        acc = 0.0
        j = idx
        while acc < dist:
            acc += self.seg_len[j % n]
            j += 1
            if j - idx > n:
                break
        return j % n

    # --- control -------------------------------------------------------------------------------
    def act_from(self, track, state) -> np.ndarray:
        """Env action for the car `state` (a CarState) on `track` (env.unwrapped.track)."""
        if self._track_id != id(track):
            self._prepare(track)
        p = self.p
        pos = np.array([state.x, state.y])
        h = state.heading
        forward = np.array([-np.sin(h), np.cos(h)])
        right = np.array([np.cos(h), np.sin(h)])
        speed = float(np.hypot(state.vx, state.vy))

        i = self._nearest(pos)
        lookahead = p.lookahead + p.lookahead_per_speed * speed
        target = self.pts[self._walk(i, lookahead)]
        d = target - pos
        alpha = np.arctan2(d @ right, d @ forward)  # > 0: target to the right
        dist = max(float(np.hypot(*d)), 1e-3)
        delta = np.arctan(2.0 * WHEELBASE * np.sin(alpha) / dist)
        steer = float(np.clip(p.steer_gain * delta / MAX_WHEEL_ANGLE, -1.0, 1.0))

        # Target speed: the curvature ahead, reachable by braking.
        n = len(self.pts)
        ahead = np.arange(i, i + n)
        dist_ahead = self.cum[ahead] - self.cum[i]
        ahead, dist_ahead = ahead[dist_ahead <= p.preview], dist_ahead[dist_ahead <= p.preview]
        v_curve = np.sqrt(p.a_lat / np.maximum(self.kappa[ahead % n], 1e-6))
        v_target = float(np.min(np.sqrt(np.minimum(v_curve, p.v_max) ** 2 + 2.0 * p.a_brake * dist_ahead)))
        v_target = float(np.clip(v_target, p.v_min, p.v_max))

        if speed < v_target:
            gas, brake = float(np.clip((v_target - speed) / 5.0, 0.1, 1.0)), 0.0
            gas = p.max_gas * gas * (1.0 - p.gas_steer_cut * abs(steer))
        elif speed > v_target + p.brake_margin:
            gas, brake = 0.0, p.brake
        else:
            gas, brake = 0.0, 0.0
        return np.array([steer, gas, brake], dtype=np.float32)

    def act(self, env) -> np.ndarray:
        """Env action for the env's current state (any wrapper stack over CarRacingEnv)."""
        base = env.unwrapped
        return self.act_from(base.track, base.car_state())
