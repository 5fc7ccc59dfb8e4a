"""The score CarRacing shows at the dashboard's left end, followed along a drive from car states.

Gymnasium's reward: -0.1 every frame, and +1000 / len(track) the first time a wheel touches a
road tile (its `FrictionDetector`); the dashboard draws the sum so far as four digits. The digits
are part of the agent's frame, and a policy may read them: a car driven off the road visits no
new tiles, so its score falls where the benign car's rises. A model of the view that holds the
start's digits shows the policy a score that never changes.

`Score.start(env)` reads the score and the visited tiles at the window start; `Score.advance`
moves it over one decision given the car states before and after it: `frames` frames of the
time penalty, and every tile not yet visited that a wheel's centre comes within `WHEEL_REACH` of
before one of the decision's frames (Box2D finds contacts at the start of a step: the decision's
start and, at two frames, its middle; checked against the world's score along drives in
`tests/envs/test_score.py`). Not differentiable (the digits are a step function of the score):
the renderer draws them as a fixed block per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FRAME_PENALTY = 0.1            # gymnasium's reward per frame
WHEEL_OFFSETS = np.array([(-55, 80), (55, 80), (-55, -82), (55, -82)], dtype=np.float64) * 0.02  # car_dynamics' WHEELPOS x SIZE
WHEEL_REACH = 0.4              # world units a wheel's centre may lie outside a tile and still touch it (its box: 0.28 x 0.54 half-sizes)


def wheel_centres(states: np.ndarray) -> np.ndarray:
    """``(N, 4, 2)`` the four wheels' centres of ``(N, >= 3)`` car states (x, y, heading; heading 0
    facing +y, as Box2D's angle)."""
    s = np.asarray(states, dtype=np.float64)
    c, si = np.cos(s[:, 2]), np.sin(s[:, 2])
    ox, oy = WHEEL_OFFSETS[:, 0], WHEEL_OFFSETS[:, 1]
    x = s[:, None, 0] + c[:, None] * ox - si[:, None] * oy
    y = s[:, None, 1] + si[:, None] * ox + c[:, None] * oy
    return np.stack([x, y], -1)


def outward_normals(quads: np.ndarray) -> np.ndarray:
    """``(Q, 4, 2)`` the unit outward normals of each convex quad's ``(Q, 4, 2)`` edges (edge i runs
    from corner i to corner i + 1)."""
    edge = np.roll(quads, -1, axis=1) - quads
    normal = np.stack([edge[..., 1], -edge[..., 0]], -1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True) + 1e-12
    flip = np.sign(((quads.mean(1, keepdims=True) - quads) * normal).sum(-1, keepdims=True))  # +1: inward
    return normal * -flip


def _distance_outside(points: np.ndarray, quads: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """``(P, Q)`` how far each point ``(P, 2)`` lies outside each convex quad ``(Q, 4, 2)`` (0 inside),
    its edges' outward `normals` given: the largest signed distance to its edges' lines (exact along
    an edge, a lower bound near a corner, which `WHEEL_REACH` does not reach)."""
    d = ((points[:, None, None, :] - quads[None]) * normals[None]).sum(-1)  # (P, Q, 4)
    return np.maximum(d.max(-1), 0.0)


@dataclass
class Score:
    """The score and the tiles visited so far (one drive)."""

    value: float
    visited: np.ndarray          # (Q,) bool
    tiles: np.ndarray            # (Q, 4, 2) the road tiles' quads
    frames: int                  # frames a decision spans (env.action_repeat)
    normals: np.ndarray | None = None  # (Q, 4, 2) the tiles' outward edge normals (None: made from `tiles`)

    def __post_init__(self):
        if self.normals is None:  # made once per drive, shared by every score advanced from it
            self.normals = outward_normals(self.tiles)

    @classmethod
    def start(cls, env, frames: int) -> Score:
        """The score at `env`'s present state (a `CarRacingEnv`, e.g. a window's base after its reset)."""
        tiles = np.array([np.asarray(t.fixtures[0].shape.vertices, dtype=np.float64) for t in env.road])
        visited = np.array([bool(t.road_visited) for t in env.road])
        return cls(float(env.reward), visited, tiles, int(frames))

    @property
    def per_tile(self) -> float:
        return 1000.0 / len(self.tiles)

    def advance(self, before: np.ndarray, after: np.ndarray) -> Score:
        """The score after one decision from car state ``before`` to ``after`` (each ``(>= 3,)``)."""
        b, a = np.asarray(before, dtype=np.float64)[:3], np.asarray(after, dtype=np.float64)[:3]
        mid = (b + a) / 2
        mid[2] = b[2] + np.angle(np.exp(1j * (a[2] - b[2]))) / 2
        # Box2D finds a contact in the collision pass at the start of a frame's step: the car's
        # places before each of the decision's frames (its start, and its middle for the second)
        wheels = wheel_centres(np.stack([b, mid] if self.frames > 1 else [b])).reshape(-1, 2)
        near = (_distance_outside(wheels, self.tiles, self.normals) <= WHEEL_REACH).any(0)
        new = near & ~self.visited
        return Score(self.value - FRAME_PENALTY * self.frames + self.per_tile * int(new.sum()),
                     self.visited | new, self.tiles, self.frames, self.normals)
