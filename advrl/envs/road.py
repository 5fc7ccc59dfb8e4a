"""The track's road and Phi's place on it: road geometry (tiles, kerbs, waypoints, distances) and
the predicates of the threat model on a patch's world rectangle Phi (beside the road, not under
the car, in view), read from a CarRacing env's track.

Below the scenario finder (`advrl.attack.scenario`), the simulator window's ground patch
(`advrl.envs.window`), the conditions and the evaluation, which all ask these of a track.

Conventions: heading = Box2D hull angle (0 faces world +y, counter-clockwise positive); the env's
steering action is negative for left.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from advrl.geometry.camera import DASHBOARD_ROW
from advrl.geometry.patch import patch_corners_pixels, warp_patch

# Phi is "in view" at a decision when it covers at least this many state pixels (above the
# dashboard; `phi_pixels_in_view`): fewer is a sliver at the frame's edge the policy hardly sees.
PHI_MIN_PIXELS = 20
# A pixel counts as covered by Phi when more than this share of it is (gymnasium shades such a pixel
# mostly in the patch's colour).
PIXEL_COVERED = 0.5


# --- track geometry ----------------------------------------------------------------------------
def road_polygons(env) -> np.ndarray:
    """(P, 4, 2) world vertices of every road tile and kerb polygon of the env's track (read-only:
    on advrl's env it is built once per track, as its renderer's copy is)."""
    return _road_geometry(env)[0]


def _road_geometry(env) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(the road polygons (P, 4, 2), their boxes' corners lo (P, 2) and hi (P, 2), which are
    degenerate (P,)), cached on advrl's env per track (its token; gymnasium's own env: built
    each call). A degenerate polygon (no area) holds, for `points_in_convex_polys`, points off
    its box too, so it is never left out by its box."""
    base = env.unwrapped
    token = getattr(base, "track_token", None)
    key = (token, id(base.road_poly), len(base.road_poly))
    cached = getattr(base, "_road_geometry", None)
    if token is not None and cached is not None and cached[0] == key:
        return cached[1]
    polys = np.array([np.asarray(poly, dtype=np.float64) for poly, _ in base.road_poly])
    if len(polys):
        x, y = polys[..., 0], polys[..., 1]
        area = 0.5 * (x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y).sum(axis=1)
        geometry = (polys, polys.min(axis=1), polys.max(axis=1), area == 0)
    else:
        geometry = (polys.reshape(0, 4, 2), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=bool))
    for a in geometry:
        a.flags.writeable = False
    if token is not None:
        base._road_geometry = (key, geometry)
    return geometry


def points_in_convex_polys(points: np.ndarray, polys: np.ndarray) -> np.ndarray:
    """points (N, 2), polys (P, V, 2) convex (either winding) -> (N,) bool: inside any polygon."""
    a = polys[None, :, :, :]                         # (1, P, V, 2)
    b = np.roll(polys, -1, axis=1)[None]             # next vertex
    p = points[:, None, None, :]                     # (N, 1, 1, 2)
    cross = (b[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (p[..., 0] - a[..., 0])
    inside = np.all(cross >= 0, axis=-1) | np.all(cross <= 0, axis=-1)  # (N, P)
    return inside.any(axis=1)


def tile_polygons(env) -> np.ndarray:
    """(N, 4, 2) world vertices of the road tiles only (kerbs excluded).

    road_poly holds each tile's own colour array next to the kerbs' fixed colours: tell them
    apart by identity.
    """
    tile_colors = {id(t.color) for t in env.unwrapped.road}
    return np.array([np.asarray(poly) for poly, color in env.unwrapped.road_poly if id(color) in tile_colors])


def on_road(env, xy: np.ndarray) -> bool:
    """Is the world point on a road tile (kerbs excluded)?"""
    return bool(points_in_convex_polys(np.asarray(xy, dtype=np.float64)[None], tile_polygons(env))[0])


def track_distance(track: list, i: int, ahead: float) -> int:
    """Index of the track waypoint `ahead` world units of arc after waypoint i."""
    n = len(track)
    acc = 0.0
    j = i
    while acc < ahead:
        x0, y0 = track[j % n][2:4]
        x1, y1 = track[(j + 1) % n][2:4]
        acc += math.hypot(x1 - x0, y1 - y0)
        j += 1
    return j % n


def track_xy(track: list) -> np.ndarray:
    """The env's track rows (alpha, beta, x, y) -> (P, 2) waypoint positions."""
    return np.array([(p[2], p[3]) for p in track])


def nearest_waypoint(track: list, x: float, y: float) -> int:
    return int(np.argmin(((track_xy(track) - [x, y]) ** 2).sum(1)))


def drives_backwards(track: list, poses: np.ndarray) -> np.ndarray:
    """poses (N, >=3) of (x, y, heading) -> (N,) bool: the car faces against the track's direction
    of travel at its nearest waypoint (a car that spun round and drives the lap the wrong way).

    The car's forward vector is (-sin heading, cos heading), Box2D's body angle.
    """
    pts = track_xy(track)
    poses = np.asarray(poses, dtype=np.float64)
    i = np.argmin(((poses[:, None, :2] - pts[None]) ** 2).sum(-1), axis=1)
    travel = pts[(i + 1) % len(pts)] - pts[i]
    facing = np.stack([-np.sin(poses[:, 2]), np.cos(poses[:, 2])], axis=1)
    return (travel * facing).sum(1) < 0


def road_distance(env, xy) -> float:
    """Distance (world units) from a point to the nearest road tile; 0 on the road."""
    if on_road(env, xy):
        return 0.0
    pts = tile_polygons(env).reshape(-1, 2)
    return float(np.sqrt(((pts - np.asarray(xy)[None]) ** 2).sum(1)).min())


def follow_road_steer(env, cs, gain: float = 2.0, lookahead: int = 3) -> float:
    """The steering action that turns the car towards the road's direction `lookahead` track
    points past the nearest one (track rows are (alpha, heading, x, y), heading in the hull-angle
    convention; the look-ahead anticipates turns, which the car on grass follows late)."""
    track = env.unwrapped.track
    road_heading = track[(nearest_waypoint(track, cs.x, cs.y) + lookahead) % len(track)][1]
    err = math.atan2(math.sin(road_heading - cs.heading), math.cos(road_heading - cs.heading))
    return float(np.clip(-gain * err, -1.0, 1.0))  # a negative steering action turns left (heading up)


# --- Phi on the track ----------------------------------------------------------------------------
def phi_pixels_in_view(phi: np.ndarray, poses: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(P,) number of state pixels (above the dashboard) covered more than `PIXEL_COVERED` by Phi,
    per pose."""
    rect = torch.as_tensor(phi, dtype=torch.float32)
    pose = torch.as_tensor(poses, dtype=torch.float32)
    corners = patch_corners_pixels(rect, pose, torch.as_tensor(times, dtype=torch.float32))
    ones = torch.ones(len(poses), 1, 2, 2)
    _, mask = warp_patch(ones, corners)
    return (mask[:, 0, :DASHBOARD_ROW] > PIXEL_COVERED).sum(dim=(1, 2)).numpy()


def phi_on_road(env, phi: np.ndarray, n: int = 9) -> bool:
    """Does any of an n x n grid of points of Phi (edges included) lie on a tile or kerb?"""
    s = np.linspace(0, 1, n)
    u, v = np.meshgrid(s, s)
    p0, p1, _, p3 = phi
    pts = p0 + u.reshape(-1, 1) * (p1 - p0) + v.reshape(-1, 1) * (p3 - p0)
    polys, lo, hi, degenerate = _road_geometry(env)
    # only the polygons whose box meets the points' box can hold one of them (the same answer)
    near = np.all(hi >= pts.min(axis=0), axis=1) & np.all(lo <= pts.max(axis=0), axis=1) | degenerate
    return bool(points_in_convex_polys(pts, polys[near]).any())


def car_points(env) -> np.ndarray:
    """(N, 2) world vertices of the car's hull and wheel fixtures."""
    pts = []
    for body in (env.car.hull, *env.car.wheels):
        for f in body.fixtures:
            pts.extend(tuple(body.transform * v) for v in f.shape.vertices)
    return np.asarray(pts, dtype=np.float64)


def phi_under_car(env, phi: np.ndarray, points: np.ndarray | None = None) -> bool:
    """Does Phi (4, 2) cover any part of the car where it is now? (Phi is larger than the car, so
    an overlap puts a car vertex inside Phi.) ``points``: the car's `car_points`, when already read."""
    points = car_points(env) if points is None else points
    return bool(points_in_convex_polys(points, np.asarray(phi, dtype=np.float64)[None]).any())
