"""CarRacing with a fast 96x96 renderer, render skipping, a car-state accessor and snapshots.

`CarRacingEnv` subclasses gymnasium's `CarRacing`: the physics, reward, termination, observation
space and dtype are gymnasium's own code (we only replace `_render` for the 96x96 state), so a
policy that drives gymnasium's CarRacing-v3 drives this env and vice versa.

- ``renderer="fast"`` (default) draws the 96x96 state with `advrl.envs.fast_renderer`;
  ``renderer="gymnasium"`` keeps gymnasium's pygame path (1000x800 window shrunk to 96x96).
- ``skip_next_render()``: the next `step` does its physics but draws nothing (the action-repeat
  wrapper uses it for all but the last frame of a repeat; nobody sees those frames).
- ``car_state()``: the car's pose and motion, the attack's delta_t.
- ``snapshot()`` / ``restore(snap)``: jump back to a saved state without reset, track generation
  or burn-in (see `advrl.envs.snapshot`).
- ``set_ground_patch(patch, phi)`` / ``clear_ground_patch()``: a gray patch lying on the ground,
  drawn by either renderer under the car and the dashboard (see `advrl.envs.ground_patch`).
- ``occlusion()``: the share of each state pixel drawn over the ground (the car, the dashboard):
  where a patch on the ground cannot show.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from gymnasium.envs.box2d import car_racing as _gym_car_racing
from gymnasium.envs.box2d.car_racing import CarRacing

RENDERERS = ("fast", "gymnasium")
_TRACK_TOKENS = itertools.count(1)  # one per generated track, process-wide

# gymnasium's renderer skips a polygon when no vertex lies in the window grown by MAX_SHAPE_DIM;
# the ground's polygons are left out before that test only when they miss it by this many pixels
# more (the test on the rest is gymnasium's own, on its own coordinates)
CULL_SLACK_PX = 8.0


def _grass_polygons() -> list[list[tuple[float, float]]]:
    """gymnasium's grass squares, in the order its `_render_road` draws them."""
    d = _gym_car_racing.GRASS_DIM
    return [[(d * x + d, d * y + 0), (d * x + 0, d * y + 0), (d * x + 0, d * y + d), (d * x + d, d * y + d)]
            for x in range(-20, 20, 2) for y in range(-20, 20, 2)]


_GRASS = _grass_polygons()
_GRASS_XY = np.array(_GRASS, dtype=np.float64)


def maybe_visible(polygons: np.ndarray, zoom: float, translation, angle: float) -> np.ndarray:
    """(N, V, 2) world polygons -> (N,) bool: False where gymnasium's renderer surely draws
    nothing of the polygon (no vertex within `CULL_SLACK_PX` of its grown window, at the zoom,
    translation and angle of its `_render`); True where it may."""
    c, s = np.cos(angle), np.sin(angle)
    x = (polygons[..., 0] * c - polygons[..., 1] * s) * zoom + translation[0]
    y = (polygons[..., 0] * s + polygons[..., 1] * c) * zoom + translation[1]
    m = _gym_car_racing.MAX_SHAPE_DIM + CULL_SLACK_PX
    inside = (x >= -m) & (x <= _gym_car_racing.WINDOW_W + m) & (y >= -m) & (y <= _gym_car_racing.WINDOW_H + m)
    return inside.any(axis=-1)


@dataclass(frozen=True)
class CarState:
    """The car's state delta_t: world pose, motion, steering and simulated time.

    heading is Box2D's hull angle in radians (0 = facing +y); the camera looks along it.
    """

    x: float
    y: float
    heading: float
    vx: float
    vy: float
    yaw_rate: float
    steer: float
    t: float

    @property
    def speed(self) -> float:
        return float(np.hypot(self.vx, self.vy))

    FIELDS = ("x", "y", "heading", "vx", "vy", "yaw_rate", "steer", "t")

    def as_array(self) -> np.ndarray:
        """(8,) float64 in the order of `CarState.FIELDS`."""
        return np.array([getattr(self, f) for f in self.FIELDS], dtype=np.float64)


class CarRacingEnv(CarRacing):
    """gymnasium CarRacing with a choice of renderer (see the module docstring)."""

    # gymnasium's renderer: leave out the ground polygons its clip test would skip (the same
    # pixels); False on an env, or on the class for every env, draws through its own _render_road
    cull_ground = True

    def __init__(
        self,
        render_mode: str | None = None,
        renderer: str = "fast",
        verbose: bool = False,
        lap_complete_percent: float = 0.95,
        domain_randomize: bool = False,
        continuous: bool = True,
    ):
        if renderer not in RENDERERS:
            raise ValueError(f"renderer={renderer!r} is not known; allowed: {', '.join(RENDERERS)}")
        if not continuous:
            raise ValueError("continuous=False is not supported: advrl's policies use continuous actions")
        super().__init__(
            render_mode=render_mode,
            verbose=verbose,
            lap_complete_percent=lap_complete_percent,
            domain_randomize=domain_randomize,
            continuous=continuous,
        )
        self.renderer = renderer
        self._skip_render = False
        self._fast = None  # built lazily: it caches the track's polygons
        self._occluder = None  # a FastRenderer used only for `occlusion()` (gymnasium renderer)
        self.ground_patch = None  # advrl.envs.ground_patch.PlacedPatch or None
        self.draw_frames = True  # False: no frame is drawn (replays whose frames nobody sees)
        self._road_xy = None  # (which track, (N, 4, 2) road polygons, their vertex lists)
        self._sync_wheel_tiles_after_step = False  # set by restore()
        self.track_token = 0  # which track is loaded (0: none yet); snapshots compare it
        self.state = None

    # --- rendering -----------------------------------------------------------------------------
    def skip_next_render(self) -> None:
        """Do not draw the state on the next `step` (its observation is the previous frame)."""
        self._skip_render = True

    def set_ground_patch(self, patch, phi) -> None:
        """Lay ``patch`` (h, w) normalised gray on the ground at the world rectangle ``phi``
        (4, 2): both renderers draw it from the next frame on (see `advrl.envs.ground_patch`)."""
        from advrl.envs.ground_patch import PlacedPatch

        self.ground_patch = PlacedPatch(patch, phi)

    def clear_ground_patch(self) -> None:
        self.ground_patch = None

    def _render_road(self, zoom, translation, angle):
        if self.cull_ground:
            self._render_ground_culled(zoom, translation, angle)
        else:
            super()._render_road(zoom, translation, angle)
        if self.ground_patch is not None:  # on the ground: after the road, before the car
            self.ground_patch.draw_gymnasium(self, zoom, translation, angle)

    def _render_ground_culled(self, zoom, translation, angle):
        """gymnasium's `_render_road` (the field, the grass, the road, in its order, each polygon
        through its `_draw_colored_polygon`), without the Python work on the ~1200 polygons of
        which a frame shows a few dozen: those `maybe_visible` rules out are not passed on. The
        pixels are gymnasium's (tested against its own `_render_road`)."""
        b = _gym_car_racing.PLAYFIELD
        field = [(b, b), (b, -b), (-b, -b), (-b, b)]
        self._draw_colored_polygon(self.surf, field, self.bg_color, zoom, translation, angle, clip=False)
        for i in np.flatnonzero(maybe_visible(_GRASS_XY, zoom, translation, angle)):
            self._draw_colored_polygon(self.surf, _GRASS[i], self.grass_color, zoom, translation, angle)
        key = (self.track_token, id(self.road_poly), len(self.road_poly))
        if self._road_xy is None or self._road_xy[0] != key:
            polys = [[(p[0], p[1]) for p in poly] for poly, _ in self.road_poly]
            self._road_xy = (key, np.array(polys, dtype=np.float64).reshape(len(polys), -1, 2), polys)
        _, xy, polys = self._road_xy
        if len(polys):
            for i in np.flatnonzero(maybe_visible(xy, zoom, translation, angle)):
                # the colour read now: a visited tile is recoloured in place
                color = [int(c) for c in self.road_poly[i][1]]
                self._draw_colored_polygon(self.surf, polys[i], color, zoom, translation, angle)

    def occlusion(self) -> np.ndarray:
        """(96, 96) float32 in [0, 1]: how much of each pixel of the current state the car and the
        dashboard cover (1 on the dashboard rows), as the fast renderer draws them (its car
        matches gymnasium's)."""
        if self.car is None:
            raise RuntimeError("occlusion() called before reset()")
        from advrl.envs.fast_renderer import FastRenderer

        if self.renderer == "fast":
            if self._fast is None:
                self._fast = FastRenderer()
            return self._fast.occlusion(self)
        if self._occluder is None:
            self._occluder = FastRenderer()
        return self._occluder.occlusion(self)

    def _render(self, mode: str):
        if mode == "state_pixels":
            if (self._skip_render or not self.draw_frames) and self.state is not None:
                self._skip_render = False
                return self.state.copy()  # a fresh array each step, as gymnasium's checker asks
            self._skip_render = False
            if self.renderer == "fast":
                if self._fast is None:
                    from advrl.envs.fast_renderer import FastRenderer

                    self._fast = FastRenderer()
                return self._fast.render(self)
        return super()._render(mode)

    # --- episode -------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise TypeError(f"seed={seed!r} must be an int or None (got {type(seed).__name__})")
        self._skip_render = False
        self._sync_wheel_tiles_after_step = False
        self.state = None
        self.track_token = next(_TRACK_TOKENS)  # before super().reset: it renders the first frame
        return super().reset(seed=seed, options=options)

    def step(self, action):
        out = super().step(action)
        if self._sync_wheel_tiles_after_step:
            from advrl.envs.snapshot import sync_wheel_tiles

            sync_wheel_tiles(self)
            self._sync_wheel_tiles_after_step = False
        return out

    # --- state ---------------------------------------------------------------------------------
    def car_state(self) -> CarState:
        """The car's current `CarState` (world units, radians, seconds)."""
        if self.car is None:
            raise RuntimeError("car_state() called before reset()")
        hull = self.car.hull
        vx, vy = hull.linearVelocity
        return CarState(
            x=float(hull.position[0]),
            y=float(hull.position[1]),
            heading=float(hull.angle),
            vx=float(vx),
            vy=float(vy),
            yaw_rate=float(hull.angularVelocity),
            steer=float(self.car.wheels[0].joint.angle),
            t=float(self.t),
        )

    def snapshot(self):
        """Everything needed to come back to this exact state (see `advrl.envs.snapshot`)."""
        from advrl.envs.snapshot import take_snapshot

        return take_snapshot(self)

    def restore(self, snap) -> np.ndarray:
        """Return to a state saved by `snapshot()`; returns the 96x96x3 state of that moment."""
        from advrl.envs.snapshot import restore_snapshot

        return restore_snapshot(self, snap)
