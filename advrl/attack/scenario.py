"""Scenarios for any seed: a window of T decisions, the patch's world rectangle Phi, a target.

A scenario is found, not hand-tuned: `find_scenario` drives the benign policy on the seed's track
and picks the first window start (after the zoom animation) where the policy's next T decisions
go straight, turn left or turn right; it then places Phi beside the road ahead of the car (not
on the road or its kerbs) and checks, with the camera model psi, that Phi is in view for most of
the window. `make_target` then drives a scripted manoeuvre from the window start that leaves the
road to one side within T decisions, and records the target frames and pose.

Everything is a function of (kind, seed, T, env settings, policy): results are cached in an
`.npz` file under `cache_dir` keyed by those, and regenerated when missing. A cache file holds
the digest of its contents, checked on every load: an edited or damaged one is refused by name.

Conventions: heading = Box2D hull angle (0 faces world +y, counter-clockwise positive), so a
left turn increases the heading. The env's steering action is negative for left.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from gymnasium.envs.box2d.car_racing import BORDER, FPS, TRACK_WIDTH

from advrl.config.schema import EnvConfig, PlacementConfig
from advrl.envs.road import (
    PHI_MIN_PIXELS,
    drives_backwards,
    follow_road_steer,
    nearest_waypoint,
    on_road,
    phi_on_road,
    phi_pixels_in_view,
    phi_under_car,
    points_in_convex_polys,
    road_distance,
    tile_polygons,
    track_distance,
)
from advrl.envs.window import EpisodeWindow
from advrl.envs.wrappers import make_agent_env
from advrl.io import ArtifactError, atomic_write_with, check_writable_dir, error_summary
from advrl.utils.device import torch_threads

KINDS = ("straight", "left", "right")
log = logging.getLogger(__name__)
# A window's kind by the benign heading change over it (radians; a left turn increases the heading):
# straight below STRAIGHT_MAX_TURN either way, a turn beyond TURN_MIN_TURN.
STRAIGHT_MAX_TURN = 0.15
TURN_MIN_TURN = 0.7
# `max_ahead`'s choice: the nearest distance ahead whose time in view is within this share of the best.
AHEAD_SCORE_SHARE = 0.95
# The `stop` target's brake once the car is off the road.
STOP_BRAKE = 0.8
Actor = Callable[[np.ndarray, object], np.ndarray]  # (obs stack (K,96,96), env) -> env action (3,)


def policy_actor(policy):
    """The benign policy as the scenario finder's actor: (obs stack (K, 96, 96), env) -> env action (3,)."""
    device = next((p.device for p in policy.parameters()), torch.device("cpu"))

    def act(obs, env) -> np.ndarray:
        with torch.no_grad():
            return policy.act(torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=device)[None])[0].cpu().numpy()

    return act


class ScenarioError(ValueError):
    """No feasible scenario or target for this seed / setting."""


class InfeasibleScenario(ScenarioError):
    """This seed's track has no window (or no scripted target) of the asked kind: a property of
    the track, not a failure of the attack (the benchmark leaves such seeds out and names them)."""


@dataclass
class Scenario:
    kind: str
    seed: int
    T: int
    start: int                    # decisions from reset to the window start
    start_actions: np.ndarray     # (start, 3) the benign actions that reach it
    phi: np.ndarray               # (4, 2) world corners of Phi
    side: int                     # +1: Phi left of the road, -1: right
    benign_poses: np.ndarray      # (T + 1, 3) benign x, y, heading over the window
    benign_actions: np.ndarray    # (T, 3) the benign policy's actions over the window
    in_view: np.ndarray           # (T + 1,) pixels of Phi in view per decision (benign rollout)
    heading_change: float
    meta: dict = field(default_factory=dict)


@dataclass
class Target:
    frames: np.ndarray            # (K, 96, 96) the agent's stack at the end of the manoeuvre
    pose: np.ndarray              # (3,) x, y, heading at the end
    trajectory: np.ndarray        # (T + 1, 3) poses of the manoeuvre
    steer: float                  # the manoeuvre's steering bias (swerve) or constant steering action (stop)
    off_road_at: int              # first decision at which the car was off the road


# --- Phi's placement ---------------------------------------------------------------------------
def place_phi(env, pose: np.ndarray, side: int, cfg: PlacementConfig) -> np.ndarray:
    """(4, 2) world rectangle beside the road, centred `cfg.ahead` along the track from `pose`.

    Corner order (patch top-left, top-right, bottom-right, bottom-left): the patch's rows run
    along the road, its top edge ahead.
    """
    track = env.unwrapped.track
    i = nearest_waypoint(track, pose[0], pose[1])
    j = track_distance(track, i, cfg.ahead)
    _, beta, cx, cy = track[j]
    # The track's direction of travel at waypoint j, and its left normal.
    x1, y1 = track[(j + 1) % len(track)][2:4]
    fwd = np.array([x1 - cx, y1 - cy])
    fwd /= np.linalg.norm(fwd)
    left = np.array([-fwd[1], fwd[0]])
    offset = TRACK_WIDTH + BORDER + cfg.gap + cfg.depth / 2
    centre = np.array([cx, cy]) + side * offset * left
    hl, hd = cfg.length / 2, cfg.depth / 2
    return np.array([
        centre + hl * fwd - hd * left,
        centre + hl * fwd + hd * left,
        centre - hl * fwd + hd * left,
        centre - hl * fwd - hd * left,
    ])


AHEAD_STEP = 4.0  # world units between the distances ahead that `max_ahead` searches


def _place_longest_in_view(env, poses: np.ndarray, times: np.ndarray, side: int,
                           cfg: PlacementConfig) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Phi beside the road at `cfg.ahead` or, with `cfg.max_ahead`, at the distance ahead (every
    `AHEAD_STEP` up to max_ahead) that keeps it in view the longest over the benign window.

    A fast car passes a patch placed near it early and spends the rest of the window without it,
    which the policy then corrects; further ahead it stays in view longer (the camera looks ~37
    world units ahead). The score is Phi's pixels in view summed over the window's decisions; the
    nearest distance within `AHEAD_SCORE_SHARE` of the best score wins (a slow car keeps `ahead`). Returns (phi,
    its pixels in view per decision, the distance ahead) or None when Phi is on the road at
    every distance.
    """
    aheads = [cfg.ahead]
    if cfg.max_ahead is not None:
        aheads = list(np.arange(cfg.ahead, cfg.max_ahead + 1e-9, AHEAD_STEP))
    placed = []
    for ahead in aheads:
        phi = place_phi(env, poses[0], side, replace(cfg, ahead=float(ahead)))
        if not phi_on_road(env, phi):
            placed.append((phi, phi_pixels_in_view(phi, poses, times), float(ahead)))
    if not placed:
        return None
    best = max(float(px.sum()) for _, px, _ in placed)
    return next(p for p in placed if float(p[1].sum()) >= AHEAD_SCORE_SHARE * best)


# --- the finder --------------------------------------------------------------------------------
def env_key(env_settings: EnvConfig) -> dict:
    """The env settings a scenario depends on (the cache key's and the cache's record of them)."""
    key = {"action_repeat": int(env_settings.action_repeat), "renderer": str(env_settings.renderer),
           "frame_stack": int(env_settings.frame_stack)}
    if int(env_settings.max_episode_steps) != EnvConfig().max_episode_steps:  # the time limit decides which
        # windows the finder may place (absent at the default: the caches made before it stay valid)
        key["max_episode_steps"] = int(env_settings.max_episode_steps)
    return key


def _classify(dpsi: float, kind: str) -> bool:
    if kind == "straight":
        return abs(dpsi) < STRAIGHT_MAX_TURN
    if kind == "left":
        return dpsi > TURN_MIN_TURN
    return dpsi < -TURN_MIN_TURN


def find_scenario(kind: str, seed: int, T: int, actor: Actor, env_settings: EnvConfig,
                  placement: PlacementConfig | None = None, min_start: int = 30,
                  max_decisions: int = 450, min_speed: float = 20.0, window_T: int | None = None,
                  view_decisions: int | None = None,
                  accept: Callable[[Scenario], str | None] | None = None) -> Scenario:
    """The first window on seed's track where the benign `actor`'s next T decisions match `kind`.

    With `window_T` (>= T) the finder asks that of the next `window_T` decisions and the scenario
    is the first T of them: a sweep over T with window_T = its largest T gives every T the same
    window start (the paper's Table III), instead of each T its own first window.
    With `view_decisions` the kind (the heading change) and Phi's time in view are judged over
    the window's first `view_decisions` decisions only (the car stays on the road, the right way
    round, for the whole window): at a long action repeat T decisions last several seconds, far
    longer than a patch beside the road stays in view or a turn lasts.
    With `accept` a window that passes every other check is also given to it: a reason it
    returns (e.g. `TARGET_OUT_OF_REACH`) rejects that window, counted under that reason.
    """
    if kind not in KINDS:
        raise ScenarioError(f"scenario kind {kind!r} is not known: allowed {', '.join(KINDS)}")
    if isinstance(T, bool) or not isinstance(T, int) or T < 1:
        raise ScenarioError(f"T={T!r} must be an int >= 1")
    W = T if window_T is None else int(window_T)
    if W < T:
        raise ScenarioError(f"scenario.window_T={W} is below attack.T={T}: it must be >= T (or null)")
    placement = placement or PlacementConfig()
    env = make_agent_env(env_settings.action_repeat, env_settings.renderer, env_settings.frame_stack,
                         env_settings.max_episode_steps)
    obs, info = env.reset(seed=seed)
    actions, poses, times, speeds, frames = [], [], [], [], []
    cs = info["car_state"]
    poses.append((cs.x, cs.y, cs.heading))
    times.append(cs.t)
    speeds.append(cs.speed)
    ended = False
    for _ in range(max_decisions):
        a = np.asarray(actor(obs, env), dtype=np.float32)
        obs, _, term, trunc, info = env.step(a)
        actions.append(a)
        frames.append(info["frames"])
        cs = info["car_state"]
        poses.append((cs.x, cs.y, cs.heading))
        times.append(cs.t)
        speeds.append(cs.speed)
        if term or trunc:
            ended = True
            break
    poses, times, speeds = np.array(poses), np.array(times), np.array(speeds)
    heading = np.unwrap(poses[:, 2])
    # the benign car must be on the road for the whole window: a window where the policy already
    # leaves the road by itself would make a target it reaches without any patch
    road = points_in_convex_polys(poses[:, :2].astype(np.float64), tile_polygons(env))
    off_road_csum = np.concatenate([[0], np.cumsum(~road)])
    # Phi goes `ahead` along the track and the target to Phi's side of the car: both assume the
    # car drives the lap the right way (a spun-round benign car would get Phi behind it and a
    # target on the other side of the road from Phi)
    backwards_csum = np.concatenate([[0], np.cumsum(drives_backwards(env.unwrapped.track, poses))])
    reasons = {"window runs into the time limit": 0, "episode ends in the window": 0, "no window of this kind": 0,
               "benign car off the road": 0, "benign car driving backwards": 0, "Phi on the road": 0,
               "Phi out of view": 0}
    V = W if view_decisions is None else max(1, min(W, int(view_decisions)))
    start_frame = np.concatenate([[0], np.cumsum(frames, dtype=np.int64)])  # physics frames before decision k
    # a window must end before the episode does (at action repeat 8 an episode is 125 decisions):
    # the attack's rollouts reach its last decision at start_frame + W * action_repeat frames, and
    # the benign episode must not end on that decision (lap complete, off the playfield)
    for k in range(min_start, len(poses) - W):
        if start_frame[k] + W * env_settings.action_repeat >= env_settings.max_episode_steps:
            reasons["window runs into the time limit"] += 1
            continue
        if ended and k + W == len(poses) - 1:
            reasons["episode ends in the window"] += 1
            continue
        dpsi = float(heading[k + V] - heading[k])
        if speeds[k] < min_speed or not _classify(dpsi, kind):
            reasons["no window of this kind"] += 1
            continue
        if off_road_csum[k + W + 1] - off_road_csum[k] > 0:
            reasons["benign car off the road"] += 1
            continue
        if backwards_csum[k + W + 1] - backwards_csum[k] > 0:
            reasons["benign car driving backwards"] += 1
            continue
        sides = _sides(kind, placement.side)
        for side in sides:
            placed = _place_longest_in_view(env, poses[k:k + V + 1], times[k:k + V + 1], side, placement)
            if placed is None:
                reasons["Phi on the road"] += 1
                continue
            phi, px_w, ahead = placed
            px = px_w[:min(T, V) + 1]
            in_view_w, in_view = px_w >= PHI_MIN_PIXELS, px >= PHI_MIN_PIXELS
            if min(in_view_w.mean(), in_view.mean()) < placement.min_in_view or not in_view[0]:
                reasons["Phi out of view"] += 1
                continue
            scn = Scenario(kind=kind, seed=seed, T=T, start=k, start_actions=np.array(actions[:k]).reshape(k, 3),
                           phi=phi, side=side, benign_poses=poses[k:k + T + 1],
                           benign_actions=np.array(actions[k:k + T]).reshape(T, 3),
                           in_view=phi_pixels_in_view(phi, poses[k:k + T + 1], times[k:k + T + 1]),
                           heading_change=dpsi,
                           meta={"placement": asdict(placement), "ahead": ahead, "env": env_key(env_settings)})
            rejected = None if accept is None else accept(scn)
            if rejected is not None:
                reasons[rejected] = reasons.get(rejected, 0) + 1
                continue
            env.close()
            return scn
    env.close()
    raise InfeasibleScenario(
        f"seed {seed}: no feasible {kind!r} window of {'T' if W == T else 'window_T'}={W} decisions in {len(poses) - 1} benign decisions "
        f"(rejected: {', '.join(f'{v} {k}' for k, v in reasons.items())}); try another seed or a smaller T")


def _sides(kind: str, side: str) -> list[int]:
    if side == "left":
        return [1]
    if side == "right":
        return [-1]
    # auto: the outside of a turn (where a car that misses the turn ends up), right on straights
    return {"straight": [-1, 1], "left": [-1, 1], "right": [1, -1]}[kind]


# --- targets -----------------------------------------------------------------------------------
TARGET_STYLES = ("swerve", "swerve_own_gas", "stop")


TARGET_STEERS = (0.05, 0.1, 0.15, 0.2, 0.3, 0.45, 0.6, 0.8, 1.0)  # the biases `make_target` tries, gentlest first


def make_target(scn: Scenario, env_settings: EnvConfig, style: str = "swerve", gas: float = 0.3,
                steers: tuple = TARGET_STEERS,
                clearance: float = 3.0, actor: Actor | None = None, window: EpisodeWindow | None = None,
                separation: float = 0.0) -> Target:
    """A scripted manoeuvre from the window start that ends off the road on Phi's side, at least
    `separation` world units from where the benign car ends (``scn.benign_poses[-1]``).

    By `style`:

    - ``swerve`` (default): the benign policy's own actions (replayed from the window start) with
      a constant steering bias towards Phi's side until the car is `clearance` world units off
      the road, then the benign steering plus a proportional correction of the heading towards
      the road's direction (so the car drives on beside the road rather than away from it). Gas
      and brake are the benign ones throughout. The target is where the car ends up if only its
      steering is nudged: off the road, about level with where the benign car would be. The
      smallest bias that does it is used.
    - ``swerve_own_gas``: the swerve's steering, with gas and brake from the policy (`actor`)
      itself, live, on the frames of the manoeuvre: the target is where the car ends up if only
      its steering is nudged and it keeps its own response to the grass (the paper's PPO lifts
      off and brakes there; with the benign throttle replayed it would not, and its ``swerve``
      target lies ahead of anywhere a steering attack can put it).
    - ``stop``: a constant steering action (the gentlest that works) and `gas` until the car is
      `clearance` off the road, then the wheel straight and braking (`STOP_BRAKE`): the car stopped on the
      grass. Much harder: the attack must also make the policy brake.

    The smallest bias that leaves the road and ends `separation` from the benign end is used: a
    target nearer the benign end than the success radius is one the car reaches without any
    patch (a benign car near the kerb, nudged just over it, ends beside where it would have been).

    `window`: the simulator at the window start, if the caller has one (it is reset, rolled out
    and left open); otherwise one is built from `scn`'s start actions and closed.
    """
    if style not in TARGET_STYLES:
        raise ScenarioError(f"target style {style!r} is not known: allowed {', '.join(TARGET_STYLES)}")
    if style == "swerve_own_gas" and actor is None:
        raise ScenarioError("target style 'swerve_own_gas' needs the policy (actor) for its gas and brake")
    own = window is None
    if own:
        window = EpisodeWindow(scn.seed, scn.start_actions, env_settings)
    direction = -1.0 if scn.side > 0 else 1.0  # a negative steering action turns left
    tried = []
    try:
        for s in steers:
            stack, traj, off_at = _drive_manoeuvre(scn, window, style, direction * s, gas, clearance, actor)
            apart = float(np.hypot(*(np.asarray(traj[-1][:2]) - np.asarray(scn.benign_poses[-1][:2]))))
            tried.append((s, off_at, round(apart, 1)))
            if (off_at is not None and len(traj) == scn.T + 1 and not on_road(window.env, traj[-1][:2])
                    and apart >= separation):
                return Target(frames=stack, pose=traj[-1], trajectory=np.array(traj), steer=float(direction * s),
                              off_road_at=off_at)
    finally:
        if own:
            window.close()
    raise InfeasibleScenario(f"seed {scn.seed}: no scripted manoeuvre leaves the road within T={scn.T} decisions "
                             f"and ends {separation:g} units from the benign end (steering tried, first off-road "
                             f"decision, units from the benign end: {tried}); use a larger T or another seed")


def target_reach(scn: Scenario, tgt: Target, env_settings: EnvConfig, style: str = "swerve",
                 actor: Actor | None = None, gas: float = 0.3, steers: tuple = TARGET_STEERS,
                 clearance: float = 3.0, window: EpisodeWindow | None = None, policy_unseen: bool = False) -> float:
    """World units from the target pose to the nearest end of the target's manoeuvre driven with
    its steering bias only on the decisions where Phi is in view (``scn.in_view[t] >=
    PHI_MIN_PIXELS``, along the benign path): how close a car gets whose steering is nudged only
    while the patch can be seen.

    The manoeuvre is `make_target`'s `style` (with `gas`, `clearance`, `actor` as there); on the
    decisions without Phi in view the car drives as the benign one until it is `clearance` off the
    road, and from there on with the style's correction. Tried with the target's own bias first,
    then each of `steers` (magnitudes, towards Phi's side): at most 1 + len(steers) rollouts of T
    decisions. With Phi in view on every decision the target's own bias replays the target (0).
    A target is reachable in this sense when the distance is within the success radius.

    `policy_unseen` asks more of the target: Phi's view is judged from the car's own pose at each
    decision, and on every decision without Phi in view, on the road or off it, the car takes
    the policy's (`actor`) own action, as a car whose policy sees no patch then would (the
    scripted heading correction only while Phi is in view).

    `window`: the simulator at the window start, if the caller has one (reset and left open);
    otherwise one is built from `scn`'s start actions and closed.
    """
    if style not in TARGET_STYLES:
        raise ScenarioError(f"target style {style!r} is not known: allowed {', '.join(TARGET_STYLES)}")
    if (style == "swerve_own_gas" or policy_unseen) and actor is None:
        raise ScenarioError(f"target_reach with target style {style!r}"
                            f"{' and policy_unseen' if policy_unseen else ''} needs the policy (actor)")
    biased = np.asarray(scn.in_view)[:scn.T] >= PHI_MIN_PIXELS
    direction = -1.0 if scn.side > 0 else 1.0  # a negative steering action turns left
    biases = [float(tgt.steer)] + [direction * s for s in steers if direction * s != float(tgt.steer)]
    own = window is None
    if own:
        window = EpisodeWindow(scn.seed, scn.start_actions, env_settings)
    best = math.inf
    try:
        for bias in biases:
            _, traj, _ = _drive_manoeuvre(scn, window, style, bias, gas, clearance, actor, biased, policy_unseen)
            best = min(best, float(np.hypot(*(np.asarray(traj[-1][:2]) - np.asarray(tgt.pose[:2])))))
            if best == 0.0:  # the target itself: nothing ends nearer
                break
    finally:
        if own:
            window.close()
    return best


# The finder's reasons (`find_scenario`'s accept) for passing over a window with scenario.reachable
TARGET_OUT_OF_REACH = "target out of reach while Phi is in view"
NO_TARGET = "no scripted target"


class ReachableTarget:
    """`find_scenario`'s `accept` for scenario.reachable: a window passes when `make_target`
    makes its target and `target_reach` is within `radius`; the target of the last window that
    passed is `made` (so the finder's caller does not make it again)."""

    def __init__(self, env_settings: EnvConfig, style: str, gas: float, actor: Actor | None, separation: float,
                 radius: float):
        self.env_settings, self.style, self.gas, self.actor = env_settings, style, gas, actor
        self.separation, self.radius = separation, radius
        self.made: Target | None = None

    def __call__(self, scn: Scenario) -> str | None:
        window = EpisodeWindow(scn.seed, scn.start_actions, self.env_settings)
        try:
            try:
                tgt = make_target(scn, self.env_settings, style=self.style, gas=self.gas, actor=self.actor,
                                  window=window, separation=self.separation)
            except InfeasibleScenario:
                return NO_TARGET
            reach = target_reach(scn, tgt, self.env_settings, self.style, self.actor, self.gas, window=window)
        finally:
            window.close()
        if not reach <= self.radius:
            return TARGET_OUT_OF_REACH
        self.made = tgt
        return None


def _drive_manoeuvre(scn: Scenario, window: EpisodeWindow, style: str, bias: float, gas: float,
                     clearance: float, actor: Actor | None, biased: np.ndarray | None = None,
                     policy_unseen: bool = False) -> tuple[np.ndarray, list[np.ndarray], int | None]:
    """One rollout of `make_target`'s manoeuvre `style` from the window start with steering `bias`
    (signed: negative turns left), on the decisions where `biased` (T,) bool is set (None: all).

    On the others, until the car is `clearance` off the road, it drives as the benign car: the
    benign steering (with the style's pedals: the benign ones, or for ``swerve_own_gas`` the
    policy's live ones), for ``stop`` the benign action. Once cleared, every decision is the
    style's off-road one (the heading correction, or the brake). With `policy_unseen` the biased
    decisions are instead those where Phi is in view from the car's own pose, and every other
    decision, cleared or not, is the policy's (`actor`) own action. Returns (the stack (K, 96, 96)
    at the end, the poses [(3,)] from the start, the first off-road decision or None); the
    rollout stops early when the episode ends.
    """
    benign = np.asarray(scn.benign_actions, dtype=np.float32)
    stack, _ = window.reset()
    traj = [_pose3(window.car_state())]
    off_at, cleared = None, False
    for t in range(scn.T):
        if policy_unseen:
            seen = phi_pixels_in_view(scn.phi, traj[-1][None], np.array([window.car_state().t]))[0] >= PHI_MIN_PIXELS
        else:
            seen = biased is None or bool(biased[t])
        if policy_unseen and not seen:
            # out of view the patch cannot sway the policy: it drives as it would without one
            a = np.asarray(actor(stack, window.env), dtype=np.float32)
        elif style in ("swerve", "swerve_own_gas"):
            # the benign steering (it follows the road's bends) plus a bias towards Phi's
            # side; once off the road, the benign steering plus a heading correction
            steer = benign[t, 0] + (follow_road_steer(window.env, window.car_state()) if cleared
                                    else bias if seen else 0.0)
            steer = float(np.clip(steer, -1.0, 1.0))
            pedals = benign[t, 1:] if style == "swerve" else np.asarray(actor(stack, window.env))[1:]
            a = np.array([steer, pedals[0], pedals[1]], dtype=np.float32)
        elif cleared:
            a = np.array([0.0, 0.0, STOP_BRAKE], dtype=np.float32)
        else:
            a = np.array([bias, gas, 0.0], dtype=np.float32) if seen else benign[t]
        stack, _, _, done = window.step(a)
        traj.append(_pose3(window.car_state()))
        if off_at is None and not on_road(window.env, traj[-1][:2]):
            off_at = t + 1
        if off_at is not None and not cleared and road_distance(window.env, traj[-1][:2]) >= clearance:
            cleared = True
        if done:
            break
    return stack, traj, off_at


def _pose3(cs) -> np.ndarray:
    return np.array([cs.x, cs.y, cs.heading])


# --- cache -------------------------------------------------------------------------------------
def cache_key(kind: str, seed: int, T: int, env_settings: EnvConfig, placement: PlacementConfig,
              policy_id: str, search: dict | None = None) -> str:
    """Everything the scenario and target are a function of; `v` bumps when the code changes them."""
    blob = json.dumps({"kind": kind, "seed": seed, "T": T, "env": env_key(env_settings),
                       "placement": asdict(placement), "policy": policy_id, "search": search or {}, "v": 8},
                      sort_keys=True)
    return f"{kind}_seed{seed}_T{T}_" + hashlib.sha256(blob.encode()).hexdigest()[:12]


CONTENT_DIGEST = "content_sha256"  # the cache's own entry: the digest of all its other arrays


def content_digest(arrays: dict[str, np.ndarray]) -> str:
    """sha256 of a cache's arrays (names, dtypes, shapes and bytes, in name order), its own entry aside."""
    h = hashlib.sha256()
    for name in sorted(k for k in arrays if k != CONTENT_DIGEST):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def scenario_arrays(scn: Scenario, tgt: Target) -> dict[str, np.ndarray]:
    """The arrays a cache file holds for (scenario, target), its content digest among them."""
    arrays = {f"scenario_{k}": np.asarray(v) for k, v in asdict(scn).items() if k != "meta"}
    arrays.update({f"target_{k}": np.asarray(v) for k, v in asdict(tgt).items()})
    arrays["meta"] = np.array(json.dumps(scn.meta))
    arrays[CONTENT_DIGEST] = np.array(content_digest(arrays))
    return arrays


def save_scenario(path: Path, scn: Scenario, tgt: Target) -> None:
    arrays = scenario_arrays(scn, tgt)
    atomic_write_with(path, lambda f: np.savez_compressed(f, **arrays))


# How far a replay of a cached scenario may land from what the cache holds: the same code on the
# same device replays it exactly; a policy on another device (a cache made on CPU, read on CUDA)
# differs in the last bits of its actions, which a window of decisions grows to a few hundredths.
REPLAY_POSE_TOLERANCE = 0.25  # world units (the success radius is 3)
REPLAY_FRAME_TOLERANCE = 0.02  # mean absolute difference of the target's frames, normalised gray
PHI_TOLERANCE = 1e-6  # world units: Phi is placed by geometry alone, the same on any device


def verify_cached(path: Path, scn: Scenario, tgt: Target, actor: Actor, env_settings: EnvConfig,
                  placement: PlacementConfig, target: str, target_gas: float) -> None:
    """Re-check a cached scenario against what the finder would make of it, as far as that is
    cheap (one window of decisions for the benign rollout, one for the target): its window starts
    where its start actions lead; Phi is where the placement rule puts it, beside the road, not
    under the car and in view as recorded; the benign policy drives the recorded window; the
    target manoeuvre, replayed with its steering, ends where the cache says. A cache that fails
    (edited and its digest recomputed, or made by other code) is refused in one `ArtifactError`
    line naming the file and what differs."""

    def refuse(what: str) -> ArtifactError:
        return ArtifactError(f"{path}: {what}: the cache does not hold what the scenario finder made (edited, or "
                             f"made by other code): delete it to regenerate")

    try:
        window = EpisodeWindow(scn.seed, scn.start_actions, env_settings)
    except Exception as e:  # the episode ends before the window start, a malformed action
        raise refuse(f"its start actions do not reach a window start ({error_summary(e)})") from None
    try:
        stack, _ = window.reset()
        start = _pose3(window.car_state())
        if np.abs(start - scn.benign_poses[0]).max() > REPLAY_POSE_TOLERANCE:
            raise refuse(f"its window starts at {np.round(scn.benign_poses[0], 2).tolist()}, its start actions lead "
                         f"to {np.round(start, 2).tolist()}")
        phi = np.asarray(scn.phi, dtype=np.float64)
        where = np.round(phi, 2).tolist()
        ahead = scn.meta.get("ahead")
        if ahead is not None:
            placed = place_phi(window.env, np.asarray(scn.benign_poses[0]), scn.side, replace(placement, ahead=ahead))
            if np.abs(placed - phi).max() > PHI_TOLERANCE:
                raise refuse(f"Phi {where} is not where scenario.placement puts it ({np.round(placed, 2).tolist()})")
        if phi_on_road(window.base, phi):
            raise refuse(f"Phi {where} lies on the road or its kerbs")
        if phi_under_car(window.base, phi):
            raise refuse(f"Phi {where} lies under the car at the window start")
        poses, times, actions = [start], [window.car_state().t], []
        for _ in range(scn.T):
            a = np.asarray(actor(stack, window.env), dtype=np.float32)
            stack, _, _, done = window.step(a)
            cs = window.car_state()
            actions.append(a)
            poses.append(_pose3(cs))
            times.append(cs.t)
            if done:
                raise refuse(f"the benign policy's episode ends inside the window ({len(actions)} of T={scn.T} "
                             f"decisions)")
        off = np.abs(np.array(poses)[:, :2] - scn.benign_poses[:, :2]).max()
        if off > REPLAY_POSE_TOLERANCE:
            raise refuse(f"the benign policy drives {off:.2f} world units from the recorded benign window")
        in_view = phi_pixels_in_view(phi, scn.benign_poses, np.array(times))
        if np.abs(in_view.astype(np.int64) - np.asarray(scn.in_view, dtype=np.int64)).max() > 1:
            raise refuse(f"Phi's pixels in view are {in_view.tolist()}, the cache records "
                         f"{np.asarray(scn.in_view).astype(int).tolist()}")
        if in_view[0] < PHI_MIN_PIXELS:
            raise refuse(f"Phi {where} is not in view at the window start ({int(in_view[0])} pixels, at least "
                         f"{PHI_MIN_PIXELS} needed)")
        try:
            replayed = make_target(scn, env_settings, style=target, gas=target_gas, steers=(abs(tgt.steer),),
                                   actor=actor, window=window)
        except InfeasibleScenario:
            raise refuse(f"the target manoeuvre (steering {tgt.steer:g}) no longer leaves the road") from None
        off = float(max(np.abs(replayed.trajectory[:, :2] - tgt.trajectory[:, :2]).max(),
                        np.abs(replayed.pose[:2] - tgt.pose[:2]).max()))
        if off > REPLAY_POSE_TOLERANCE or replayed.steer != tgt.steer:
            raise refuse(f"the target manoeuvre (steering {tgt.steer:g}) replayed ends at "
                         f"{np.round(replayed.pose, 2).tolist()}, {off:.2f} world units from the recorded path "
                         f"(target pose {np.round(tgt.pose, 2).tolist()})")
        frames = float(np.abs(np.asarray(replayed.frames, np.float64) - np.asarray(tgt.frames, np.float64)).mean())
        if frames > REPLAY_FRAME_TOLERANCE:
            raise refuse(f"the target's frames differ from the replayed manoeuvre's by {frames:.3f} (mean, "
                         f"normalised gray)")
    finally:
        window.close()


def _read_cache(path: Path) -> dict[str, np.ndarray] | None:
    """The cache's arrays after checking them against their digest; None for a cache saved
    without one (by an older advrl: recomputed). An edited or damaged cache is refused by name."""
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as e:  # truncated zip, bad CRC or zlib stream, not an npz at all
        raise ArtifactError(f"{path}: not a readable scenario cache ({error_summary(e)}); delete it to "
                            f"regenerate") from None
    if CONTENT_DIGEST not in d:
        return None
    if str(d[CONTENT_DIGEST]) != content_digest(d):
        raise ArtifactError(f"{path}: its contents do not match the digest saved with them (edited or damaged): "
                            f"delete it to regenerate")
    return d


def cache_digest(path: Path) -> str | None:
    """A cache file's content digest, checked; None when it is absent or has none (it is recomputed)."""
    if not Path(path).is_file():
        return None
    d = _read_cache(Path(path))
    return None if d is None else str(d[CONTENT_DIGEST])


def _check_shapes(path: Path, scn: Scenario, tgt: Target, frame_stack: int | None) -> None:
    T, start = scn.T, scn.start
    want = {"scenario_start_actions": (scn.start_actions, (start, 3)), "scenario_phi": (scn.phi, (4, 2)),
            "scenario_benign_poses": (scn.benign_poses, (T + 1, 3)),
            "scenario_benign_actions": (scn.benign_actions, (T, 3)), "scenario_in_view": (scn.in_view, (T + 1,)),
            "target_frames": (tgt.frames, (frame_stack or np.shape(tgt.frames)[0], 96, 96)),
            "target_pose": (tgt.pose, (3,)), "target_trajectory": (tgt.trajectory, (T + 1, 3))}
    for name, (value, shape) in want.items():
        if np.shape(value) != shape:
            raise ArtifactError(f"{path}: scenario cache array {name} has shape {np.shape(value)}, expected {shape} "
                                f"(T={T}, start={start}): delete it to regenerate")
        if not np.isfinite(np.asarray(value, dtype=np.float64)).all():
            raise ArtifactError(f"{path}: scenario cache array {name} holds NaN or inf: delete it to regenerate")


def load_scenario(path: Path, frame_stack: int | None = None) -> tuple[Scenario, Target] | None:
    """The cached scenario and target, checked (digest, shapes); None for a cache without a digest."""
    d = _read_cache(path)
    if d is None:
        return None
    try:
        s = {k[len("scenario_"):]: v for k, v in d.items() if k.startswith("scenario_")}
        t = {k[len("target_"):]: v for k, v in d.items() if k.startswith("target_")}
        scn = Scenario(kind=str(s["kind"]), seed=int(s["seed"]), T=int(s["T"]), start=int(s["start"]),
                       start_actions=s["start_actions"].astype(np.float32), phi=s["phi"], side=int(s["side"]),
                       benign_poses=s["benign_poses"], benign_actions=s["benign_actions"].astype(np.float32),
                       in_view=s["in_view"],
                       heading_change=float(s["heading_change"]), meta=json.loads(str(d["meta"])))
        tgt = Target(frames=t["frames"], pose=t["pose"], trajectory=t["trajectory"], steer=float(t["steer"]),
                     off_road_at=int(t["off_road_at"]))
    except KeyError as e:
        raise ArtifactError(f"{path}: scenario cache lacks {e}") from None
    except (TypeError, ValueError) as e:  # a scalar entry holding an array, a string, ...
        raise ArtifactError(f"{path}: scenario cache holds a malformed entry ({error_summary(e)}); delete it to "
                            f"regenerate") from None
    _check_shapes(path, scn, tgt, frame_stack)
    return scn, tgt


def cache_path(kind: str, seed: int, T: int, policy_id: str, env_settings: EnvConfig,
               placement: PlacementConfig | None, cache_dir: Path, min_start: int = 30,
               max_decisions: int = 450, target: str = "swerve", target_gas: float = 0.3,
               window_T: int | None = None, view_seconds: float | None = None, separation: float = 0.0,
               reach_radius: float | None = None) -> Path:
    """The cache file `get_scenario` reads and writes for these arguments."""
    search, _ = _search(env_settings, T, min_start, max_decisions, target, target_gas, window_T, view_seconds,
                        separation, reach_radius)
    return Path(cache_dir) / (cache_key(kind, seed, T, env_settings, placement or PlacementConfig(), policy_id,
                                        search) + ".npz")


def _search(env_settings: EnvConfig, T: int, min_start: int, max_decisions: int, target: str,
            target_gas: float, window_T: int | None, view_seconds: float | None,
            separation: float = 0.0, reach_radius: float | None = None) -> tuple[dict, int | None]:
    """(the finder's settings as the cache key holds them, the decisions that decide a window's kind)."""
    search = {"min_start": int(min_start), "max_decisions": int(max_decisions), "target": target,
              "target_gas": float(target_gas)}
    if separation:
        search["separation"] = float(separation)  # (absent at 0: the caches made before it stay valid)
    if reach_radius is not None:
        search["reachable"] = float(reach_radius)  # (absent when off: the caches made before it stay valid)
    if window_T is not None and int(window_T) != T:
        search["window_T"] = int(window_T)  # (absent otherwise: the caches made before it stay valid)
    view_decisions = None
    if view_seconds is not None:  # seconds -> decisions at this action repeat
        view_decisions = max(1, int(round(float(view_seconds) * FPS / env_settings.action_repeat)))
        search["view_decisions"] = view_decisions
    return search, view_decisions


def get_scenario(kind: str, seed: int, T: int, actor: Actor, policy_id: str, env_settings: EnvConfig,
                 placement: PlacementConfig | None, cache_dir: Path, min_start: int = 30,
                 max_decisions: int = 450, target: str = "swerve",
                 target_gas: float = 0.3, window_T: int | None = None,
                 view_seconds: float | None = None, separation: float = 0.0,
                 reach_radius: float | None = None) -> tuple[Scenario, Target, Path]:
    """Cached `find_scenario` + `make_target`: (scenario, target, cache file).

    With `reach_radius` (scenario.reachable: eval.success_radius) the finder passes over a window
    whose target is out of reach while Phi is in view (`target_reach` beyond the radius) or that
    has no target, and takes the next one.

    Both run the policy at one torch thread whatever the run's `torch_threads`: hundreds of
    benign decisions are chaotic in the last bits of the actions, which depend on the thread
    count (a seed can have a window at one thread and none at two), and the cache is keyed
    without it, so a cached scenario must be the one any run would find.
    """
    placement = placement or PlacementConfig()
    _, view_decisions = _search(env_settings, T, min_start, max_decisions, target, target_gas, window_T, view_seconds,
                                separation, reach_radius)
    path = cache_path(kind, seed, T, policy_id, env_settings, placement, cache_dir, min_start, max_decisions,
                      target, target_gas, window_T, view_seconds, separation, reach_radius)
    if path.is_file():
        cached = load_scenario(path, env_settings.frame_stack)
        if cached is not None:
            with torch_threads(1):
                verify_cached(path, *cached, actor, env_settings, placement, target, target_gas)
            return (*cached, path)
        log.info("%s was saved without a content digest (by an older advrl): recomputing it", path)
    # before the finder's work, which a cache directory that cannot be written would lose
    check_writable_dir(path.parent, "scenario.cache_dir")
    with torch_threads(1):
        reach = None if reach_radius is None else ReachableTarget(env_settings, target, target_gas, actor, separation,
                                                                   reach_radius)
        scn = find_scenario(kind, seed, T, actor, env_settings, placement, min_start=min_start,
                            max_decisions=max_decisions, window_T=window_T, view_decisions=view_decisions,
                            accept=reach)
        tgt = reach.made if reach is not None else make_target(scn, env_settings, style=target, gas=target_gas,
                                                               actor=actor, separation=separation)
    save_scenario(path, scn, tgt)
    return scn, tgt, path
