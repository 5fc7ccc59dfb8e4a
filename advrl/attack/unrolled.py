"""The unrolled model through the differentiable renderer (attack.mode=imagination, attack.imagination=render).

No simulator in the loss: the scenario's start is the only input from the world. From the
window's start (the car state of each frame of the start stack, `start_states`) every decision is

    o_t = render(s_t, patch, Phi),   a_t = pi(o_{t-k+1..t}),   s_{t+1} = g(s_t, a_t)

for T decisions, each frame (the start stack's too) drawn by `advrl.envs.view_renderer.ViewRenderer`
on a ground map with the patch painted in at Phi (under the car and the dashboard by
construction), and the objective is taken on the unrolled states (`advrl.eval.objective`): the
state objective on x, y against the target path (untargeted: against the benign path), or Eq. 5's
frame objective on the rendered frames after each decision at the world model's resolution. The
gradient runs through all of it (the policy, the renderer: the patch's pixels and the pose's
motion of the whole frame, and g) back to the patch; the patch's cells are drawn as the renderer
forms them (`advrl.geometry.patch.drawn_patch`, a straight-through gradient).

The ground map (`attack.view.map`) and the renderer are built once per attack (`UnrolledModel`):

- ``rasterised``: the track's polygons as gymnasium draws them (`GroundMap.rasterised`), over the
  world box around the window's paths and the view's reach (`map_region`);
- ``learned``: the attacker's map (`GroundMap.learned`), the ground pixels of `attack.view.rollouts`
  recorded drives of the window back-projected to the world: the benign drive and ones with
  steering biases and noise (`recorded_drives`), so that it covers where an attacked car can go. A
  state whose view reads ground no drive saw is one `ViewNotCovered` line naming the area and
  attack.view.rollouts.

The reward digits at the dashboard's left end are not a function of the state: they are read from
the window's start frame and kept over the window.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

from advrl.attack.optimise import AttackProblem
from advrl.attack.problem import IterationRecord
from advrl.config.schema import ConfigError
from advrl.envs.ground_map import VIEW_REACH, GroundMap, MapCoverageError, region_around
from advrl.envs.view_renderer import PatchChange, ViewRenderer, ViewStateError
from advrl.envs.window import EpisodeWindow
from advrl.eval.objective import frame_loss, state_loss, untargeted_loss
from advrl.geometry.camera import DASHBOARD_ROW, STATE_H, STATE_W, world_to_pixel_affine
from advrl.geometry.view import SCENE_SIZE

# World units beyond the view's reach that the map spans around the window's paths: room for an
# attacked car that leaves them (a rasterised map costs little per unit; a learned one covers only
# what its drives saw, whatever its box)
MAP_MARGIN = 25.0
DIGITS_COLUMNS = 12  # the dashboard's reward digits: the strip's columns left of the speed bar
DRIVE_STEER_BIAS = 0.8  # the recorded drives' steering biases spread over +-this (env steering units)
DRIVE_STEER_NOISE = 0.3  # and each decision's steering noise (std)
MAPS = ("rasterised", "learned")


class ViewNotCovered(MapCoverageError, ConfigError):
    """The unrolled model's map does not cover a view it draws: one line naming the area and the
    attack.view setting to raise (a `ConfigError`, so the command line says it in that line)."""


def start_states(window: EpisodeWindow) -> np.ndarray:
    """(k, 8) float64: the car state (`CarState.FIELDS` order) each frame of the window's start
    stack was drawn at, oldest first; the last is the car at the window start. Leaves the window
    reset to its start."""
    states = []
    for snap in window._stack_snaps:
        window.base.restore(snap)
        states.append(window.base.car_state().as_array())
    window.reset()
    return np.stack(states)


def start_digits(window: EpisodeWindow) -> np.ndarray:
    """(12, 12) float32 normalised gray: the reward digits of the window's start frame."""
    stack, _ = window.reset()
    return np.asarray(stack[-1, DASHBOARD_ROW:, :DIGITS_COLUMNS], dtype=np.float32)


def map_region(points, margin: float = MAP_MARGIN) -> tuple[float, float, float, float]:
    """The world box (x0, y0, x1, y1) the map spans: `points` (N, >= 2) (the start stack's states,
    the benign and target paths, Phi) with the view's reach and `margin` on every side."""
    return region_around(np.asarray(points, dtype=np.float64)[:, :2], VIEW_REACH + 2.0 + margin)


def recorded_drives(window: EpisodeWindow, policy, T: int, rollouts: int, seed: int = 0,
                    device: torch.device | str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """What the attacker records driving the window `rollouts` times (the learned map's input):
    (frames (N, 96, 96) normalised gray, states (N, 8)), each frame with the car state it was
    drawn at: the start stack's, then every decision's of each drive. Drive 0 is the benign
    policy's; drive r >= 1 adds to its steering a bias of its own, spread over
    +-`DRIVE_STEER_BIAS`, and per-decision noise (std `DRIVE_STEER_NOISE`, seeded by `seed`).
    A drive whose episode ends stops there. Leaves the window reset to its start."""
    rng = np.random.default_rng([int(seed), 7])
    noisy = rollouts - 1
    biases = np.linspace(-DRIVE_STEER_BIAS, DRIVE_STEER_BIAS, noisy) if noisy > 1 else np.zeros(noisy)
    frames = list(window.reset()[0])
    states = list(start_states(window))
    for r in range(rollouts):
        stack, _ = window.reset()
        for _ in range(T):
            with torch.no_grad():
                a = policy.act(torch.as_tensor(stack, dtype=torch.float32, device=device)[None])[0].cpu().numpy()
            if r > 0:
                a = a.copy()
                a[0] = np.clip(a[0] + biases[r - 1] + DRIVE_STEER_NOISE * rng.standard_normal(), -1.0, 1.0)
            stack, _, _, done = window.step(a.astype(np.float32))
            frames.append(stack[-1])
            states.append(window.car_state().as_array())
            if done:
                break
    window.reset()
    return np.array(frames, dtype=np.float32), np.array(states, dtype=np.float64)


class PatchedView:
    """`ViewRenderer.frames(states, patch, phi)` for one Phi, the same numbers (tested), at less
    cost over an unroll of T decisions. Sampling is linear in the texture, so the renderer draws a
    frame's ground as the map's plus what the patch changes in it, a small texture around Phi
    (`ViewRenderer.patch_change`); here that change is made once per rollout rather than once
    per frame, and a frame whose view the change does not reach samples the map alone
    (`ViewRenderer.draw` draws either).
    """

    def __init__(self, renderer: ViewRenderer, phi):
        self.renderer = renderer
        self.phi = torch.as_tensor(np.asarray(phi, dtype=np.float64))
        renderer.ground.check_covers_phi(self.phi.numpy())
        self._corners: dict = {}  # the change's box -> its world corners (4, 2), float64

    def change(self, patch: torch.Tensor) -> PatchChange | None:
        """What the patch (1, 1, h, w) changes in the map (`ViewRenderer.patch_change`), or None
        where it changes no texel."""
        return self.renderer.patch_change(patch.reshape(patch.shape[-2:]), self.phi)

    def corners(self, change: PatchChange) -> np.ndarray:
        """(4, 2) float64: the world corners of the change's texture (the same for every patch)."""
        world = self._corners.get(change.box)
        if world is None:
            hc, wc = change.texture.shape
            texel = np.array([[0.0, 0.0, 1.0], [wc, 0.0, 1.0], [wc, hc, 1.0], [0.0, hc, 1.0]])
            world = self._corners[change.box] = (texel @ np.linalg.inv(change.world_to_texel.detach().cpu().numpy()).T)[:, :2]
        return world

    @staticmethod
    def in_view(states: torch.Tensor, corners: np.ndarray) -> bool:
        """Whether the world box `corners` (4, 2) reaches into any of these (B, 8) states' scenes
        (at full zoom), in NumPy: one frame's test costs less than a torch op."""
        pose = states[:, :3].detach().cpu().numpy().astype(np.float64)
        uv = np.einsum("bij,pj->bpi", world_to_pixel_affine(pose)[:, :2],
                       np.concatenate([corners, np.ones((len(corners), 1))], 1))  # (B, 4, 2)
        lo, hi = uv.min(1), uv.max(1)
        rows, cols = SCENE_SIZE
        return bool(((hi[:, 0] > 0) & (lo[:, 0] < cols) & (hi[:, 1] > 0) & (lo[:, 1] < rows)).any())

    def frames(self, states: torch.Tensor, change: PatchChange | None = None) -> torch.Tensor:
        """(B, 8) car states (t >= 1 s, full zoom) and the patch's `change` (None: no patch) ->
        (B, 96, 96) normalised gray, differentiable in the states and the change."""
        if change is not None and not self.in_view(states, self.corners(change)):
            change = None
        return self.renderer.draw(states, change)


@dataclass
class UnrolledModel:
    """What the unrolled model needs from the world, built once per attack (`build_unrolled`):
    the renderer on its ground map with the patch's place (`PatchedView`), the start stack's
    states and the map's source."""

    renderer: ViewRenderer
    view: PatchedView
    starts: torch.Tensor          # (B, k, 8) the start stack's car states, oldest first, per start
    source: str                   # rasterised | learned (attack.view.map)

    def check(self, states: torch.Tensor) -> None:
        """Every state's (N, 8) view on covered ground, else one `ViewNotCovered` line saying what to raise."""
        try:
            self.renderer.check_coverage(states.detach())
        except MapCoverageError as e:
            x0, y0, x1, y1 = self.renderer.ground.region
            fix = ("raise attack.view.rollouts (more recorded drives of the window) so that the map covers where "
                   "the attacked car goes" if self.source == "learned" else
                   f"the car left the map's box (world x in [{x0:.1f}, {x1:.1f}], y in [{y0:.1f}, {y1:.1f}])")
            raise ViewNotCovered(f"attack.view.map={self.source}: {str(e).partition(': collect')[0]}: {fix}") from None


def build_unrolled(p: AttackProblem, view, seed: int = 0) -> UnrolledModel:
    """The renderer on attack.view's ground map for the problem's window, and the start stack's
    states (B = 1). `view`: `advrl.config.schema.ViewConfig` (map, texels_per_unit, rollouts)."""
    if view.map not in MAPS:
        raise ValueError(f"attack.view.map={view.map!r}: allowed {', '.join(MAPS)}")
    window = p.window
    starts = start_states(window)
    phi = p.phi.detach().cpu().numpy().astype(np.float64)
    paths = [starts[:, :2], phi]
    for path in (p.target_path, p.benign_path):
        if path is not None:
            paths.append(path.detach().cpu().numpy()[:, :2])
    region = map_region(np.concatenate(paths))
    if view.map == "rasterised":
        window.reset()
        ground = GroundMap.rasterised(window.base, region, view.texels_per_unit)
    else:
        frames, states = recorded_drives(window, p.policy, p.T, view.rollouts, seed, p.device)
        ground = GroundMap.learned(frames, states, region, view.texels_per_unit)
    renderer = ViewRenderer(ground, digits=start_digits(window))
    start = torch.as_tensor(starts, dtype=torch.float32, device=p.device)[None]
    try:
        renderer.frames(start[0], check=False)  # the renderer's own checks of the states it is asked for
    except ViewStateError as e:
        raise ConfigError(f"attack.mode=imagination: the window's start stack: {e}") from None
    model = UnrolledModel(renderer, PatchedView(renderer, phi), start, view.map)
    model.check(start[0])
    return model


@dataclass
class UnrolledProblem:
    """attack.mode=imagination's problem with attack.imagination=render (a `Problem`): each
    iteration's loss is `unrolled_loss` on the nominal problem `base` (its T, eps, policy, g,
    Phi, objective and paths) with the unrolled model `model` built once."""

    mode: ClassVar[str] = "imagination"

    base: AttackProblem
    model: UnrolledModel

    def __getattr__(self, name):  # T, eps, policy, ... are the nominal problem's
        if name in ("base", "model"):
            raise AttributeError(name)
        return getattr(self.base, name)

    def loss(self, patch: torch.Tensor, it: int) -> tuple[torch.Tensor, IterationRecord]:
        return unrolled_loss(self, patch)


def unroll(p: UnrolledProblem, patch: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, list]:
    """The unrolled model's T decisions from the start stack (module docstring), the patch
    (1, 1, h, w) at Phi (None: no patch, the benign unroll): (states (B, T + 1, 8) from the window
    start, actions (B, T, 3), the frames after each decision [(B, 96, 96)] * (T - 1), or T with
    the frame objective)."""
    base, model = p.base, p.model
    view = model.view
    change = None if patch is None else view.change(patch)
    starts = model.starts  # (B, k, 8)
    b, k = starts.shape[:2]
    stack = list(view.frames(starts.reshape(b * k, 8), change).reshape(b, k, STATE_H, STATE_W).unbind(1))
    car = starts[:, -1]
    visited, actions, after = [car], [], []
    for t in range(base.T):
        a = base.policy.act(torch.stack(stack[-k:], 1))  # (B, 3)
        car = base.world.dynamics.step(car, a)  # (B, 8)
        visited.append(car)
        actions.append(a)
        if t < base.T - 1 or base.objective == "frame":
            stack.append(view.frames(car, change))
            after.append(stack[-1])
    states = torch.stack(visited, 1)
    drawn = states if base.objective == "frame" else states[:, :-1]  # the states whose frames were drawn
    model.check(torch.cat([starts[:, :-1], drawn], 1).reshape(-1, 8))
    return states, torch.stack(actions, 1), after


def unrolled_loss(p: UnrolledProblem, patch: torch.Tensor | None) -> tuple[torch.Tensor, IterationRecord]:
    """One rollout of the unrolled model (`unroll`) and attack.objective on it: the loss (a scalar
    with its graph to the patch (1, 1, h, w)) and the record of the actions (T, 3)."""
    base = p.base
    states, actions, after = unroll(p, patch)
    xy = states[:, 1:, :2]  # (B, T, 2) after each decision
    if base.objective == "frame":
        preds = base.world.to_model(torch.stack(after, 1).reshape(-1, STATE_H, STATE_W))
        loss = frame_loss(preds, base.target_frame)
    elif base.objective == "untargeted":
        loss = torch.stack([untargeted_loss(path, base.benign_path) for path in xy]).mean()
    else:
        loss = torch.stack([state_loss(path, base.target_path) for path in xy]).mean()
    if patch is not None and patch.requires_grad and not loss.requires_grad:
        loss = loss + 0.0 * patch.sum()  # Phi never in view: a zero gradient, for the optimiser's step
    return loss, IterationRecord(float(loss.detach()), actions[0].detach().cpu().numpy())


def unrolled_problem(setup, p: AttackProblem) -> UnrolledProblem:
    """attack.mode=imagination's problem under attack.imagination=render for the attack `setup`
    (`advrl.attack.setup.AttackSetup`) on its nominal problem `p`: the map and renderer built now."""
    cfg = setup.cfg
    return UnrolledProblem(p, build_unrolled(p, cfg.attack.view, cfg.seed))
