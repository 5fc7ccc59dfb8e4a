"""Snapshots of a CarRacing state: come back to it without reset, track generation or burn-in.

The attack replays the same window start thousands of times. `take_snapshot` records what
defines the state (the track's tiles and their visited flags, the car's five Box2D bodies and
its per-wheel controls, the env's counters); `restore_snapshot` rebuilds the car in the same
world (or rebuilds the tiles first when the env is on another track) and puts it all back.

Box2D keeps two things we cannot write back directly, handled here so that a restored rollout
follows the original one:
- Joint warm-start impulses: a fresh car starts them at zero. The wheel joints converge within
  the 180 velocity iterations CarRacing uses, so the effect stays at float noise (tested: < 1e-3
  world units over 100 steps).
- Contact lists: the tiles under each wheel (`wheel.tiles`, which decide road vs grass friction)
  were last updated by the contact listener at the start of the previous `world.Step`, from the
  positions before that step's solve. A fresh car's contacts are found afresh by Box2D; we
  restore `wheel.tiles` as saved and replay, after the first step, the begin/end events that the
  original world would have fired for the tiles the wheels entered or left during that step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gymnasium.envs.box2d.car_dynamics import Car

WHEEL_ATTRS = ("gas", "brake", "steer", "phase", "omega")


@dataclass(frozen=True)
class Snapshot:
    """A saved CarRacing state. `track_token` names the track it was taken on (a fresh token
    per reset, see `CarRacingEnv.reset`): restoring onto another track rebuilds this one."""

    track_token: int
    track: tuple            # the env's `track` list (alpha, beta, x, y)
    road_vertices: tuple    # per tile, its 4 world vertices as drawn and as its fixture was made
    tile_colors: np.ndarray  # (n_tiles, 3): the contact listener recolours visited tiles
    visited: np.ndarray     # (n_tiles,) bool
    road_poly: tuple        # as drawn, in order: (vertices, fixed colour or None, tile index or -1)
    bodies: tuple           # hull then 4 wheels: (x, y, angle, vx, vy, omega_body)
    joints: tuple           # per wheel: motorSpeed
    wheels: tuple           # per wheel: dict of WHEEL_ATTRS
    wheel_tiles: tuple      # per wheel: frozenset of tile indices
    counters: dict          # reward, prev_reward, tile_visited_count, t, new_lap
    fuel_spent: float
    start_state: tuple      # (alpha, x, y) the car was built with, for a rebuilt car
    state: np.ndarray       # the rendered state at the snapshot


def _body_state(b) -> tuple:
    return (b.position[0], b.position[1], b.angle, b.linearVelocity[0], b.linearVelocity[1], b.angularVelocity)


def take_snapshot(env) -> Snapshot:
    """Record `env` (a CarRacingEnv, unwrapped) after reset/step."""
    if env.car is None or not env.road:
        raise RuntimeError("snapshot() needs an env that has been reset")
    car = env.car
    tiles = env.road
    index = {id(t): i for i, t in enumerate(tiles)}
    # road_poly holds each tile's own colour array (recoloured in place by the contact
    # listener) next to the borders' fixed colours: tell them apart by identity.
    color_owner = {id(t.color): i for i, t in enumerate(tiles)}
    road_poly = tuple(
        (tuple(map(tuple, poly)), None, color_owner[id(color)]) if id(color) in color_owner
        else (tuple(map(tuple, poly)), tuple(color), -1)
        for poly, color in env.road_poly
    )
    vertices = [None] * len(tiles)
    for poly, _, i in road_poly:
        if i >= 0:
            vertices[i] = poly
    return Snapshot(
        track_token=env.track_token,
        track=tuple(tuple(p) for p in env.track),
        road_vertices=tuple(vertices),
        tile_colors=np.array([t.color for t in tiles], dtype=np.float64),
        visited=np.array([t.road_visited for t in tiles], dtype=bool),
        road_poly=road_poly,
        bodies=tuple(_body_state(b) for b in [car.hull, *car.wheels]),
        joints=tuple(w.joint.motorSpeed for w in car.wheels),
        wheels=tuple({k: getattr(w, k) for k in WHEEL_ATTRS} for w in car.wheels),
        wheel_tiles=tuple(frozenset(index[id(t)] for t in w.tiles) for w in car.wheels),
        counters={k: getattr(env, k) for k in ("reward", "prev_reward", "tile_visited_count", "t", "new_lap")},
        fuel_spent=car.fuel_spent,
        start_state=tuple(env.track[0][1:4]),
        state=None if env.state is None else np.array(env.state, copy=True),
    )


def _rebuild_track(env, snap: Snapshot) -> None:
    """Replace the env's tiles by the snapshot's track (a different track was loaded since)."""
    env._destroy()
    env.road = []
    for i, verts in enumerate(snap.road_vertices):  # as CarRacing._create_track makes them
        env.fd_tile.shape.vertices = list(verts)
        t = env.world.CreateStaticBody(fixtures=env.fd_tile)
        t.userData = t
        t.road_visited = False
        t.road_friction = 1.0
        t.idx = i
        t.fixtures[0].sensor = True
        t.color = np.array(snap.tile_colors[i], dtype=np.float64)
        env.road.append(t)
    env.track = [tuple(p) for p in snap.track]
    env.car = None


def restore_snapshot(env, snap: Snapshot) -> np.ndarray:
    """Put `env` back into the state `snap` recorded; returns the state image of that moment."""
    same_track = env.road is not None and env.track_token == snap.track_token
    if same_track:
        env.car.destroy()
    else:
        _rebuild_track(env, snap)
        env.track_token = snap.track_token
    tiles = env.road
    for t, color, visited in zip(tiles, snap.tile_colors, snap.visited, strict=True):
        t.color[:] = color
        t.road_visited = bool(visited)
    if not same_track:  # (on the same track road_poly is still the right list: renderers cache it)
        env.road_poly = [(list(poly), tiles[i].color if i >= 0 else color) for poly, color, i in snap.road_poly]

    alpha, x, y = snap.start_state
    env.car = car = Car(env.world, alpha, x, y)
    for body, (bx, by, angle, vx, vy, w) in zip([car.hull, *car.wheels], snap.bodies, strict=True):
        body.position = (bx, by)
        body.angle = angle
        body.linearVelocity = (vx, vy)
        body.angularVelocity = w
        body.awake = True
    for wheel, attrs, speed, tile_ids in zip(car.wheels, snap.wheels, snap.joints, snap.wheel_tiles, strict=True):
        for k, v in attrs.items():
            setattr(wheel, k, v)
        wheel.joint.motorSpeed = speed
        wheel.tiles = {tiles[i] for i in tile_ids}
    car.fuel_spent = snap.fuel_spent
    for k, v in snap.counters.items():
        setattr(env, k, v)
    env._sync_wheel_tiles_after_step = True
    env.state = None if snap.state is None else snap.state.copy()
    env._skip_render = False
    return env.state


def sync_wheel_tiles(env) -> None:
    """After the first step from a restore: each wheel's tiles are the ones Box2D finds it touching.

    The fresh car's contacts began in that step's collision pass (adding the tiles entered), but
    the tiles left during the step before the snapshot never got their end event; Box2D's
    touching flags, computed in the same pass as the original's events, are the truth.
    """
    for wheel in env.car.wheels:
        touching = set()
        for edge in wheel.contacts:
            c = edge.contact
            if c.touching:
                other = edge.other.userData
                if other is not None and "road_friction" in other.__dict__:
                    touching.add(other)
        wheel.tiles = touching
