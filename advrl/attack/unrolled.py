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
the window's start frame and, by default, kept over the window. With attack.view.score=true they
follow the score (`advrl.envs.score.Score`: the time penalty and the tiles the unrolled car's
wheels reach), each row from its start's score: a car the patch drives off the road visits no new
tiles, and its policy sees its score fall (a policy may read it).

With attack.eot (`UnrolledEotProblem`) each iteration's K conditions are K rows of one batch
(`UnrolledRows`): each row its start's stack and digits, the patch at its own Phi as its
appearance has it (`advrl.envs.conditions.Condition.appear`), and the loss on its own target path;
the policy and g run once per decision on all K rows, and the K patch changes are sampled in one
batch (`advrl.envs.view_renderer.PatchChanges`). The loss is the mean over the rows, as
`advrl.attack.eot.EotProblem`'s.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch

from advrl.attack.optimise import AttackProblem, frozen_actor
from advrl.attack.problem import IterationRecord, OnNominal
from advrl.config.schema import ConfigError
from advrl.envs.conditions import NOMINAL
from advrl.envs.ground_map import VIEW_REACH, GroundMap, MapCoverageError, region_around
from advrl.envs.score import Score
from advrl.envs.view_renderer import PatchChange, PatchChanges, ViewRenderer, ViewStateError, digits_block
from advrl.envs.window import EpisodeWindow
from advrl.eval.objective import frame_loss, state_loss, untargeted_loss
from advrl.geometry.camera import DASHBOARD_ROW, STATE_H, STATE_W

log = logging.getLogger(__name__)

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


@functools.lru_cache(maxsize=4096)
def _digits_of(text: str) -> torch.Tensor:
    return torch.as_tensor(digits_block(float(text)))


def score_digits(value: float) -> torch.Tensor:
    """(12, 12) float32 normalised gray: the digits the dashboard shows for the score `value` (as
    `advrl.envs.view_renderer.digits_block` draws them), made once per shown number."""
    return _digits_of(f"{float(value):04.0f}")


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
    """The renderer at one Phi: `change` makes the patch's change of the map once per rollout
    (`ViewRenderer.patch_change`) and `frames` draws any number of frames with it
    (`ViewRenderer.draw`, which samples the change only where a view reaches it): the same
    numbers as `ViewRenderer.frames(states, patch, phi)` (tested)."""

    def __init__(self, renderer: ViewRenderer, phi):
        self.renderer = renderer
        self.phi = torch.as_tensor(np.asarray(phi, dtype=np.float64))
        renderer.ground.check_covers_phi(self.phi.numpy())

    def change(self, patch: torch.Tensor) -> PatchChange | None:
        """What the patch (1, 1, h, w) changes in the map (`ViewRenderer.patch_change`), or None
        where it changes no texel."""
        return self.renderer.patch_change(patch.reshape(patch.shape[-2:]), self.phi)

    def corners(self, change: PatchChange) -> np.ndarray:
        """(4, 2) float64: the world corners of the change's texture (`ViewRenderer.change_corners`)."""
        return self.renderer.change_corners(change)

    def in_view(self, states: torch.Tensor, corners: np.ndarray) -> bool:
        """Whether the world box `corners` (4, 2) reaches into any of these (B, 8) states' scenes
        (at full zoom): `ViewRenderer.corners_box` finds a box."""
        return self.renderer.corners_box(states, corners) is not None

    def frames(self, states: torch.Tensor, change: PatchChange | None = None) -> torch.Tensor:
        """(B, 8) car states (t >= 1 s, full zoom) and the patch's `change` (None: no patch) ->
        (B, 96, 96) normalised gray, differentiable in the states and the change."""
        return self.renderer.draw(states, change)


@dataclass
class UnrolledRows:
    """The B rows of one unroll (`unroll`), each a world the patch meets: the start stack's car
    states, Phi, the patch's appearance, the target path and the reward digits of the start."""

    starts: torch.Tensor                 # (B, k, 8) the start stacks' car states, oldest first
    phis: list                           # B x (4, 2) float64: each row's Phi
    conditions: list                     # B x `advrl.envs.conditions.Condition`: each row's appearance (gain, offset)
    targets: list | None = None          # B x (T + 1, >= 2) target paths; None: the nominal problem's
    digits: torch.Tensor | None = None   # (B, 12, w) each start's reward digits; None: the renderer's
    scores: list | None = None           # B x `advrl.envs.score.Score` at each start: the digits follow it; None: held

    def __len__(self) -> int:
        return self.starts.shape[0]


@dataclass
class UnrolledModel:
    """What the unrolled model needs from the world, built once per attack (`build_unrolled`):
    the renderer on its ground map with the patch's place (`PatchedView`), the start stack's
    states and the map's source."""

    renderer: ViewRenderer
    view: PatchedView
    starts: torch.Tensor          # (B, k, 8) the start stack's car states, oldest first, per start
    source: str                   # rasterised | learned (attack.view.map)
    actor: Callable[[torch.Tensor], torch.Tensor]  # the policy's act with its gradient (`optimise.frozen_actor`: the same numbers)
    score: Score | None = None    # the window start's score, with attack.view.score (the digits follow it)

    def nominal_rows(self) -> UnrolledRows:
        """The nominal problem's rows: its start stack(s), Phi and target, the patch as optimised."""
        b = self.starts.shape[0]
        return UnrolledRows(self.starts, [self.view.phi.numpy()] * b, [NOMINAL] * b,
                            scores=None if self.score is None else [self.score] * b)

    def check(self, states: torch.Tensor) -> None:
        """Every state's (N, 8) view on covered ground, else one `ViewNotCovered` line saying what to raise."""
        try:
            self.renderer.check_coverage(states.detach())
        except MapCoverageError as e:
            x0, y0, x1, y1 = self.renderer.ground.region
            raise self.not_covered(e, f"the car left the map's box (world x in [{x0:.1f}, {x1:.1f}], y in "
                                      f"[{y0:.1f}, {y1:.1f}])") from None

    def patch_change(self, patch: torch.Tensor, phi) -> PatchChange | None:
        """`ViewRenderer.patch_change`, its map's ground around Phi checked (`check_patch_coverage`):
        else one `ViewNotCovered` line saying what to raise."""
        try:
            return self.renderer.patch_change(patch, phi)
        except MapCoverageError as e:
            raise self.not_covered(e, "widen the map's region") from None

    def not_covered(self, e: MapCoverageError, rasterised_fix: str) -> ViewNotCovered:
        """The renderer's refusal `e` as attack.view's one line: for a learned map, raise
        attack.view.rollouts; for a rasterised one, `rasterised_fix`."""
        fix = ("raise attack.view.rollouts (more recorded drives of the window) so that the map covers where "
               "the attacked car goes and the ground around Phi" if self.source == "learned" else rasterised_fix)
        return ViewNotCovered(f"attack.view.map={self.source}: {str(e).partition(': collect')[0]}: {fix}")


def build_unrolled(p: AttackProblem, view, seed: int = 0, paths=()) -> UnrolledModel:
    """The renderer on attack.view's ground map for the problem's window, and the start stack's
    states (B = 1). `view`: `advrl.config.schema.ViewConfig` (map, texels_per_unit, rollouts).
    `paths`: more world points (N, >= 2) the map's box spans (e.g. attack.eot's starts' paths)."""
    if view.map not in MAPS:
        raise ValueError(f"attack.view.map={view.map!r}: allowed {', '.join(MAPS)}")
    window = p.window
    starts = start_states(window)
    phi = p.phi.detach().cpu().numpy().astype(np.float64)
    paths = [starts[:, :2], phi, *(np.asarray(x, dtype=np.float64)[:, :2] for x in paths)]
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
    score = None
    if view.score:
        window.reset()
        score = Score.start(window.base, p.action_repeat)
    model = UnrolledModel(renderer, PatchedView(renderer, phi), start, view.map, frozen_actor(p.policy), score)
    model.check(start[0])
    return model


@dataclass
class UnrolledProblem(OnNominal):
    """attack.mode=imagination's problem with attack.imagination=render (a `Problem`): each
    iteration's loss is `unrolled_loss` on the nominal problem `base` (its T, eps, policy, g,
    Phi, objective and paths) with the unrolled model `model` built once."""

    mode: ClassVar[str] = "imagination"

    base: AttackProblem
    model: UnrolledModel

    def loss(self, patch: torch.Tensor, it: int) -> tuple[torch.Tensor, IterationRecord]:
        return unrolled_loss(self, patch)


def unroll(p: UnrolledProblem, patch: torch.Tensor | None,
           rows: UnrolledRows | None = None) -> tuple[torch.Tensor, torch.Tensor, list]:
    """The unrolled model's T decisions (module docstring) from each row's start stack, the patch
    (1, 1, h, w) at each row's Phi with its appearance (None: no patch, the benign unroll), the B
    rows one batch of the renderer, the policy and g per decision (`rows`; None: the nominal
    problem's, `UnrolledModel.nominal_rows`): (states (B, T + 1, 8) from the window start,
    actions (B, T, 3), the frames after each decision [(B, 96, 96)] * (T - 1), or T with the
    frame objective)."""
    base, model = p.base, p.model
    renderer = model.renderer
    rows = model.nominal_rows() if rows is None else rows
    act = model.actor
    changes = None
    if patch is not None:  # each row's patch as it appears there, its change of the map made once per unroll
        cells = patch.reshape(patch.shape[-2:])
        changes = renderer.patch_changes([model.patch_change(c.appear(cells), phi)
                                          for c, phi in zip(rows.conditions, rows.phis, strict=True)])
    starts = rows.starts  # (B, k, 8)
    b, k = starts.shape[:2]
    start_changes = changes  # one change (or none) for every row, or each row's for its start stack's k frames
    if isinstance(changes, PatchChanges):
        start_changes = changes.rows(torch.arange(b).repeat_interleave(k))
    start_digits = None if rows.digits is None else rows.digits.repeat_interleave(k, 0)
    stack = list(renderer.draw(starts.reshape(b * k, 8), start_changes, start_digits)
                 .reshape(b, k, STATE_H, STATE_W).unbind(1))
    car = starts[:, -1]
    visited, actions, after = [car], [], []
    scores, digits = rows.scores, rows.digits
    for t in range(base.T):
        a = act(torch.stack(stack[-k:], 1))  # (B, 3)
        before, car = car, base.world.dynamics.step(car, a)  # (B, 8)
        visited.append(car)
        actions.append(a)
        if scores is not None:  # each row's score over the decision, its digits drawn in the next frame
            ends = torch.stack([before, car], 1).detach().double().cpu().numpy()
            scores = [s.advance(e[0], e[1]) for s, e in zip(scores, ends, strict=True)]
            digits = torch.stack([score_digits(s.value) for s in scores]).to(car.device)
        if t < base.T - 1 or base.objective == "frame":
            stack.append(renderer.draw(car, changes, digits))
            after.append(stack[-1])
    states = torch.stack(visited, 1)
    drawn = states if base.objective == "frame" else states[:, :-1]  # the states whose frames were drawn
    model.check(torch.cat([starts[:, :-1], drawn], 1).reshape(-1, 8))
    return states, torch.stack(actions, 1), after


def unrolled_loss(p: UnrolledProblem, patch: torch.Tensor | None,
                  rows: UnrolledRows | None = None) -> tuple[torch.Tensor, IterationRecord]:
    """One rollout of the unrolled model (`unroll`) and attack.objective on it, the mean over the
    rows: the loss (a scalar with its graph to the patch (1, 1, h, w)) and the record of row 0's
    actions (T, 3). Rows with targets of their own (`UnrolledRows.targets`) take the state
    objective against them; the frame and untargeted objectives are the nominal row's alone."""
    base = p.base
    states, actions, after = unroll(p, patch, rows)
    xy = states[:, 1:, :2]  # (B, T, 2) after each decision
    targets = None if rows is None else rows.targets
    if base.objective != "state" and (targets is not None or len(xy) != 1):
        raise ValueError(f"attack.objective={base.objective!r} over {len(xy)} rows: allowed only 'state' over rows "
                         f"with targets of their own (the frame and untargeted objectives are the nominal row's)")
    if base.objective == "frame":
        preds = base.world.to_model(torch.stack(after, 1).reshape(-1, STATE_H, STATE_W))
        loss = frame_loss(preds, base.target_frame)
    elif base.objective == "untargeted":
        loss = torch.stack([untargeted_loss(path, base.benign_path) for path in xy]).mean()
    else:
        targets = [base.target_path] * len(xy) if targets is None else targets
        loss = torch.stack([state_loss(path, target) for path, target in zip(xy, targets, strict=True)]).mean()
    if patch is not None and patch.requires_grad and not loss.requires_grad:
        loss = loss + 0.0 * patch.sum()  # Phi never in view: a zero gradient, for the optimiser's step
    return loss, IterationRecord(float(loss.detach()), actions[0].detach().cpu().numpy())


@dataclass
class UnrolledEotProblem(OnNominal):
    """attack.mode=imagination with attack.eot (a `Problem`): each iteration's loss is the mean
    over K conditions of the unrolled model's state objective, the K conditions one batch of it
    (`UnrolledRows`: one policy batch and one g batch per decision). The conditions are those
    `advrl.attack.eot.EotProblem` draws for the iteration (the same seed stream: K starts of the
    pool without replacement, each with a placement and an appearance the world allows); each
    becomes a row: its start's stack of car states (and the reward digits of its start frame),
    the patch drawn at its Phi as its appearance (gain, offset) has it, and the loss on its own
    target path (`BuiltStart.trajectory`).

    What the renderer does not model of a condition: the road tiles' colours at its start (a car
    recolours the tiles it visits, by a few gray levels: the map keeps the nominal window's), and
    for a learned map the ground beyond what the nominal window's recorded drives saw (a view
    there is one `ViewNotCovered` line). The first is ignored (said once in the log)."""

    mode: ClassVar[str] = "imagination"

    base: AttackProblem
    model: UnrolledModel
    starts: list                  # the pool of `advrl.attack.eot.BuiltStart`
    sampler: object               # advrl.envs.conditions.ConditionSampler
    samples: int
    seed: int
    phi0: np.ndarray              # (4, 2) float64 the nominal Phi
    _start_rows: dict = field(default_factory=dict, repr=False)  # id(start) -> (states (k, 8), digits, target, score)

    def _start(self, start) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, Score | None]:
        """A `BuiltStart`'s (start stack's car states (k, 8), reward digits (12, 12), target path
        (T + 1, 3), its score with attack.view.score else None), read once per start."""
        row = self._start_rows.get(id(start))
        if row is None:
            dev = self.base.device
            states = torch.as_tensor(start_states(start.window), dtype=torch.float32, device=dev)
            try:
                self.model.renderer.frames(states, check=False)
            except ViewStateError as e:
                raise ConfigError(f"attack.mode=imagination with attack.eot: start {start.variant}'s stack: {e}") from None
            digits = torch.as_tensor(start_digits(start.window), device=dev)
            score = None
            if self.model.score is not None:
                start.window.reset()
                score = Score.start(start.window.base, self.base.action_repeat)
            row = self._start_rows[id(start)] = (states, digits, torch.as_tensor(start.trajectory, dtype=torch.float32,
                                                                                 device=dev), score)
        return row

    def condition_rows(self, pairs) -> UnrolledRows:
        """(`BuiltStart`, `advrl.envs.conditions.Condition`) pairs as rows: each start's stack,
        digits and target path, the patch at the condition's Phi as its appearance has it."""
        states, digits, targets, phis, conditions, scores = [], [], [], [], [], []
        for start, cond in pairs:
            s, d, target, score = self._start(start)
            states.append(s)
            digits.append(d)
            targets.append(target)
            phis.append(cond.phi(self.phi0))
            conditions.append(cond)
            scores.append(score)
        return UnrolledRows(torch.stack(states), phis, conditions, targets, torch.stack(digits),
                            None if self.model.score is None else scores)

    def rows(self, it: int) -> UnrolledRows:
        """Iteration `it`'s K conditions as rows (`EotProblem.conditions`' draws)."""
        from advrl.attack.eot import iteration_draws

        return self.condition_rows((self.starts[i], cond) for i, cond in
                                   iteration_draws(self.sampler, self.starts, self.samples, self.seed, it, self.phi0))

    def loss(self, patch: torch.Tensor, it: int) -> tuple[torch.Tensor, IterationRecord]:
        return unrolled_loss(self, patch, self.rows(it))


def unrolled_problem(setup, p: AttackProblem, starts=None, judged=()) -> UnrolledProblem | UnrolledEotProblem:
    """attack.mode=imagination's problem under attack.imagination=render for the attack `setup`
    (`advrl.attack.setup.AttackSetup`) on its nominal problem `p`: the map and renderer built now;
    with attack.eot (``starts``: its pool of `advrl.attack.eot.BuiltStart`) the mean over its
    conditions, one batch (`UnrolledEotProblem`), the map's box spanning every start's path and
    those of the starts `judged` (the validation conditions `model_judge` rolls out)."""
    cfg = setup.cfg
    eot = cfg.attack.eot
    if not eot.on:
        return UnrolledProblem(p, build_unrolled(p, cfg.attack.view, cfg.seed))
    if not starts:
        raise ValueError(f"attack.eot.samples={eot.samples} with attack.mode=imagination needs the pool of starts")
    from advrl.envs.conditions import ConditionSampler

    paths = [np.asarray(s.trajectory, dtype=np.float64) for s in [*starts, *judged]]
    model = build_unrolled(p, cfg.attack.view, cfg.seed, paths)
    log.info("attack.mode=imagination with attack.eot: the road tiles' colours at each condition's start are not "
             "modelled (the map keeps the nominal window's)")
    return UnrolledEotProblem(p, model, list(starts), ConditionSampler(eot), eot.samples, cfg.seed,
                              np.asarray(setup.scenario.phi, dtype=np.float64))


def model_judge(problem, conditions, target_pose, radius: float):
    """attack.select=model's judge (`advrl.attack.optimise.Selection`), no simulator: patch ->
    (the mean state objective over the validation rows of the unrolled model, the share of rows
    whose unrolled car ends within `radius` of its target, the largest such distance).

    `problem()` gives the unrolled problem (`UnrolledProblem`, or `UnrolledEotProblem` with
    attack.eot); `conditions`: the validation (`Condition`, `BuiltStart`) pairs (the nominal one
    first), their rows one batch, each judged against its own start's target; empty (no
    attack.eot): the nominal window alone, against `target_pose` (3,)."""
    from advrl.eval import metrics as M

    cache = {}

    def judge(patch: torch.Tensor) -> tuple[float, float, float]:
        p = cache.get("problem")
        if p is None:
            p = cache["problem"] = problem()
            cache["rows"] = p.condition_rows((start, cond) for cond, start in conditions) if conditions else None
            cache["ends"] = [start.pose for _, start in conditions] if conditions else [target_pose]
        rows = cache["rows"]
        with torch.no_grad():
            states, _, _ = unroll(p, patch.detach(), rows)
        targets = [p.base.target_path] if rows is None else rows.targets
        xy = states[:, 1:, :2]
        losses = [float(state_loss(path, target)) for path, target in zip(xy, targets, strict=True)]
        ends = states[:, -1, :2].double().cpu().numpy()
        dists = [M.target_distance(end, np.asarray(pose, dtype=np.float64)[:2])
                 for end, pose in zip(ends, cache["ends"], strict=True)]
        hits = [M.is_success(d, radius) for d in dists]
        # the nominal window's check a success or not, as the world's judge has it; over conditions their share
        return float(np.mean(losses)), (hits[0] if rows is None else float(np.mean(hits))), float(np.max(dists))

    return judge
