"""Eq. 5 and Algorithm 1: optimise the patch through the policy, the world model and g.

The patch delta (1, 1, h, w) is a gray level in the agent's normalised gray, bounded by
|delta| <= eps (the official code's convention: the patch *replaces* the pixels under it).
One iteration is one rollout of the attack window and one Adam step on the objective
(`attack.objective`), with

    a_t = pi( composite(o_t, warp(delta, psi(delta_t, Phi))) )   for every frame of the stack:

The composite is the renderer's own pixel formation of a patch lying on the ground
(`advrl.geometry.patch`): the patch's cells as drawn (quantised, darkened), area-averaged into
the pixels, and only where the car and the dashboard do not cover the ground (each real frame's
occlusion, from the renderer that drew it; in imagination the car's place in the ego view).

- ``frame`` (the paper's Eq. 5, `advrl.eval.objective.frame_loss`): L = 1/T sum_t MSE( f_hat(o_t,
  a_t), o_target ), f_hat the world model's predicted next frame and o_target the target's newest
  frame, both at the world model's resolution.
- ``state`` (ours, `advrl.eval.objective.state_loss`): L = 1/T sum_t || xy_{t+1} - xy*_{t+1} ||^2,
  the car's position after each decision against the target path's, in world units^2, with the
  car's state carried by the world model's dynamics g: s_{t+1} = g(s_t, a_t). It asks for the
  target *state* (where the car goes) rather than a look-alike frame. The one-step frame
  prediction barely depends on the action, so Eq. 5 gives the patch almost no signal; the state
  through g does.

Two modes (`attack.mode`), each a problem the optimiser minimises (`advrl.attack.problem.Problem`):

- ``closed_loop`` (Alg. 1, `AttackProblem`): the real simulator, restarted from a snapshot, runs
  inside the loop and supplies o_t and the car pose; it is stepped with the detached action. The
  world model is teacher-forced on the real frames (only its LSTM state carries over), as the
  official code. With ``pose_gradient`` the car poses used to place the patch are
  ``true_pose + g(s, a) - g(s, a).detach()``: the simulator's value, g's gradient, so the
  gradient also runs through g into where the patch appears in later frames. The iteration is the
  one conditions pass (`advrl.attack.closed_loop`) at K = 1, the nominal condition; attack.eot's
  problem is the same pass over K conditions (`advrl.attack.eot.EotProblem`).
- ``imagination`` (the unrolled model): no simulator in the loop; the poses come from g and the
  gradient runs back through all T steps. o_t are the differentiable renderer's frames of g's
  states (`advrl.attack.unrolled`, the default), or with attack.imagination=vae the world model's
  own predicted frames (upsampled to 96x96 for the policy; `LossProblem` around `imagination_loss`).

Both are verified afterwards in the real simulator (`advrl.eval.window_rollout`).
"""

from __future__ import annotations

import functools
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from advrl.attack.closed_loop import (
    SURROGATE_SUPERSAMPLE,
    ConditionRun,
    _patch_frames,
    _tensor,
    closed_loop_loss,
)
from advrl.attack.problem import IterationRecord, OnNominal, Problem
from advrl.envs.conditions import NOMINAL
from advrl.envs.fast_renderer import ego_car_occlusion
from advrl.envs.window import EpisodeWindow
from advrl.eval.objective import OBJECTIVES, frame_loss, state_loss, untargeted_loss
from advrl.geometry.patch import RENDER_SUPERSAMPLE, PatchGrids, drawn_patch
from advrl.policy.networks import BetaActorCritic


@dataclass
class AttackProblem:
    """Everything one attack needs; the networks are used directly (no Lightning here). As a
    `Problem` it is the nominal closed loop (Alg. 1): the one conditions pass at K = 1, the
    scenario's own window, Phi and target; the other methods' problems hold one as their base."""

    mode: ClassVar[str] = "closed_loop"

    policy: torch.nn.Module       # .act(obs (B, K, 96, 96)) -> env actions (B, 3), differentiable
    world: torch.nn.Module        # advrl.world_model.predictor.WorldModel
    window: EpisodeWindow         # the real simulator at the window start
    phi: torch.Tensor             # (4, 2) world corners of the patch
    target_frame: torch.Tensor    # (res, res) the target frame at the world model's resolution
    T: int
    eps: float
    action_repeat: int
    pose_gradient: bool = True
    objective: str = "frame"      # frame (Eq. 5) | state (target path through g)
    target_path: torch.Tensor | None = None  # (T + 1, 3) the target manoeuvre's x, y, heading
    benign_path: torch.Tensor | None = None  # (T + 1, 3) the benign path's x, y, heading (objective untargeted)
    # False: the closed loop's gradient through the patch is the bilinear composite's (its values
    # stay the renderer model's, pass 1's); True: the renderer model's own (slower)
    exact_gradient: bool = False
    # attack.view_gradient: pass 2's frames also carry how the whole view moves with the car state,
    # the differentiable renderer's derivative along g's chain (an `advrl.attack.view_gradient.
    # ViewGradient`, built on this problem; needs pose_gradient); None: their background is the
    # simulator's, a constant
    view_gradient: object = None
    # the batched pass's leading convolutions on channels-last tensors, where that gives the same
    # numbers bit for bit (checked once per batch size and thread count: `batched_actor`)
    channels_last: bool = True

    def __post_init__(self):
        self._grids: dict[tuple[int, int], PatchGrids] = {}
        self._actor = None
        self._batched: dict[tuple, Callable] = {}
        if self.view_gradient is not None and not self.pose_gradient:
            raise ValueError("view_gradient with pose_gradient=False: allowed only with pose_gradient=True (the car "
                             "states' gradient comes through g's chain)")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"attack.objective={self.objective!r}: allowed {', '.join(OBJECTIVES)}")
        if self.objective == "state" and (self.target_path is None or self.world.dynamics is None):
            raise ValueError("attack.objective=state needs the target path and a world model with g (dynamics)")
        if self.objective == "untargeted" and (self.benign_path is None or self.world.dynamics is None):
            raise ValueError("attack.objective=untargeted needs the benign path and a world model with g (dynamics)")

    @property
    def device(self) -> torch.device:
        return self.target_frame.device

    @property
    def actor(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """The policy's act for the simulator pass (`frozen_actor`), built once."""
        if self._actor is None:
            self._actor = frozen_actor(self.policy)
        return self._actor

    def batched_actor(self, batch: int) -> Callable[[torch.Tensor], torch.Tensor]:
        """The policy's act for the batched pass at this batch size: the paper's network with its
        leading convolutions channels-last where the backend gives the same numbers there
        (`BetaActorCritic.channels_last_layers`, checked once per batch size, device and thread
        count; faster on the CPU), else its plain ``act``."""
        key = (int(batch), torch.get_num_threads(), str(self.device))
        if key not in self._batched:
            n = 0
            if self.channels_last and type(self.policy) is BetaActorCritic:
                n = self.policy.channels_last_layers(int(batch))
            self._batched[key] = functools.partial(self.policy.act, channels_last=n) if n else self.policy.act
        return self._batched[key]

    def batched_channels_last(self, batch: int) -> bool:
        """Whether `batched_actor` takes its input channels-last (then the stacks are made so)."""
        return bool(getattr(self.batched_actor(batch), "keywords", {}).get("channels_last"))

    def patch_grids(self, patch_hw: tuple[int, int], supersample: int = RENDER_SUPERSAMPLE) -> PatchGrids:
        """The no-gradient placement of a patch of this size on Phi (built once), sampling as the
        renderer forms its pixels (`RENDER_SUPERSAMPLE`; 1: bilinear, the gradient's surrogate)."""
        key = (int(patch_hw[0]), int(patch_hw[1]), int(supersample))
        if key not in self._grids:
            self._grids[key] = PatchGrids(self.phi.detach().cpu().numpy(), key[:2], supersample=key[2], cells=True)
        return self._grids[key]

    def conditions(self, it: int, patch_hw: tuple[int, int]) -> list[ConditionRun]:
        """Iteration `it`'s runs: the one nominal run (the scenario's window, Phi and target,
        condition `NOMINAL`), the same every iteration."""
        return [ConditionRun(NOMINAL, self.window, self.phi, self.patch_grids(patch_hw),
                             self.patch_grids(patch_hw, SURROGATE_SUPERSAMPLE), self.target_path)]

    def loss(self, patch: torch.Tensor, it: int) -> tuple[torch.Tensor, IterationRecord]:
        """One Alg. 1 iteration on the nominal window (`advrl.attack.closed_loop.closed_loop_loss`, K = 1)."""
        return closed_loop_loss(self, patch, self.conditions(it, tuple(patch.shape[-2:])))


@dataclass
class LossProblem(OnNominal):
    """A problem whose iteration's loss is ``loss_fn(base, patch)`` on the nominal problem `base`:
    the unrolled model's (`imagination_loss`, attack.mode=imagination), or another loss of that
    form (a reference implementation's, `benchmarks/base_attack.py`)."""

    base: AttackProblem
    loss_fn: Callable[[AttackProblem, torch.Tensor], tuple[torch.Tensor, IterationRecord]]
    mode: str                     # the method's name, for the progress bar

    def loss(self, patch: torch.Tensor, it: int) -> tuple[torch.Tensor, IterationRecord]:
        return self.loss_fn(self.base, patch)


# Adam's step for each objective when attack.lr is null: the paper's 0.005 for its Eq. 5 (a
# per-pixel MSE of normalised gray); the state objective's loss is in world units^2, another
# scale, so it has its own step, the one that did best among those compared on the benchmark
# (the untargeted objective is the same distance's, against the benign path).
DEFAULT_LR = {"frame": 0.005, "state": 0.1, "untargeted": 0.1}


def frozen_actor(policy) -> Callable[[torch.Tensor], torch.Tensor]:
    """The policy's deterministic ``act`` with frozen weights (the simulator pass's, under no_grad;
    the unrolled model's, differentiable in the observation): the paper's network's own
    plain-function form (`BetaActorCritic.frozen_actor`, the same numbers without the modules'
    per-call overhead), else its ``act``."""
    return policy.frozen_actor() if type(policy) is BetaActorCritic else policy.act


def imagination_loss(p: AttackProblem, patch: torch.Tensor) -> tuple[torch.Tensor, IterationRecord]:
    """One unrolled-model rollout: frames from the world model, poses from g, no simulator.

    Only the start stack is real. Each decision the policy sees the patched stack of imagined
    frames (decoded, upsampled to 96x96); the car state follows g; the gradient runs back
    through all T steps (policy, patch placement, LSTM, decoder and g). The patched frames are the
    renderer model's, their gradient the bilinear composite's unless ``exact_gradient``.
    """
    dev = p.device
    stack, poses = p.window.reset()  # the real start only
    k = stack.shape[0]
    size = stack.shape[-2:]
    place = p.patch_grids(patch.shape[-2:])
    drawn = drawn_patch(patch)
    plain = p.patch_grids(patch.shape[-2:], supersample=SURROGATE_SUPERSAMPLE)

    def paste(frames, poses_, times_, occ):
        """The renderer model's values; unless `exact_gradient`, the bilinear composite's gradient."""
        if p.exact_gradient:
            return _patch_frames(place, p.phi, frames, drawn, poses_, times_, occ)
        with torch.no_grad():
            value = _patch_frames(place, p.phi, frames, drawn, poses_, times_, occ)
        surrogate = _patch_frames(plain, p.phi, frames, patch, poses_, times_, occ)
        return value + (surrogate - surrogate.detach())

    patched = deque(paste(_tensor(stack, dev), _tensor(poses[:, :3], dev), _tensor(poses[:, 3], dev),
                          _tensor(p.window.occlusions, dev)), maxlen=k)
    # imagined frames: the car where it always is in the ego view (the decoder draws it there)
    ego = _tensor(ego_car_occlusion(), dev)[None]
    car = _tensor(p.window.car_state().as_array(), dev)[None]
    z = p.world.encode(_tensor(stack[-1], dev)[None])
    hidden = None
    preds, actions, car_xy = [], [], []
    for t in range(p.T):
        a = p.policy.act(torch.stack(list(patched))[None])
        z, hidden = p.world.step_latent(z, hidden, a)
        pred = p.world.decode(z)  # (1, res, res)
        preds.append(pred)
        car = p.world.dynamics.step(car, a)  # g also advances the time by one decision
        car_xy.append(car[0, :2])
        actions.append(a.detach()[0].cpu().numpy())
        if t < p.T - 1:
            frame = F.interpolate(pred[:, None], size=size, mode="bilinear", align_corners=False)[0, 0]
            patched.append(paste(frame[None], car[:, :3], car[:, 7], ego)[0])
    if p.objective == "frame":
        loss = frame_loss(torch.cat(preds), p.target_frame)
    elif p.objective == "untargeted":
        loss = untargeted_loss(torch.stack(car_xy), p.benign_path)
    else:
        loss = state_loss(torch.stack(car_xy), p.target_path)
    return loss, IterationRecord(float(loss.detach()), np.array(actions))


@dataclass
class AttackState:
    """What a resumed attack needs (saved every `save_every` iterations)."""

    iteration: int
    patch: torch.Tensor
    best_patch: torch.Tensor
    best_loss: float
    best_iteration: int
    losses: list = field(default_factory=list)
    optimiser: dict | None = None
    lr: float | None = None       # Adam's current step (back-tracking lowers it); None: the configured lr
    since_best: int = 0           # iterations since the best loss last improved
    backtracks: list = field(default_factory=list)  # iterations where the patch went back to the best
    # `Selection` (the patch judged in the real world): the best patch of the iterations since the
    # last check (the candidate), the chosen patch and its judgement, and every check made
    candidate: dict | None = None  # {"patch", "loss", "iteration"}
    chosen: dict | None = None     # {"patch", "loss", "success", "iteration"}
    checks: list = field(default_factory=list)  # [iteration, loss, success] per check
    check_distances: list = field(default_factory=list)  # per check: the car's final distance to the target (nan: not given)
    seconds: float = 0.0          # of optimisation so far, over every session of a resumed run
    first_success: dict | None = None  # {"iteration" (the patch's), "seconds"}: the first check that succeeded
    stopped: str | None = None    # why it ended before its iterations (`EarlyStop.reason`), else None

    def returned_patch(self) -> tuple[torch.Tensor, int]:
        """(the patch the attack returns, its iteration): the chosen one where a `Selection`
        judged any, else the best by the optimised loss."""
        if self.chosen is not None:
            return self.chosen["patch"], int(self.chosen["iteration"])
        return self.best_patch, int(self.best_iteration)


SUCCESS_SHARE = 0.5  # a check judged on several conditions succeeds when at least this share of them does


def succeeded(success) -> bool:
    """A check's success: True / False, or a share of conditions (at least `SUCCESS_SHARE`)."""
    return float(success) >= SUCCESS_SHARE


@dataclass(frozen=True)
class Selection:
    """Which patch the attack returns: judged with the patch drawn into the world.

    The optimised loss is the composite's, on the fast renderer's frames; success is judged with
    the patch on the ground and gymnasium's own renderer, and near the success radius the two
    part (the closed loop amplifies a gray level's difference into metres). So every `every`
    iterations the best patch of those iterations (by the optimised loss) is rolled out by
    `judge` (patch -> (the objective on that rollout, success)), and the attack returns the best
    judged one: a success before a failure, then the lower objective. This is Alg. 1's "keep the
    best patch" with the real simulator as judge; it costs one rollout per `every` iterations.
    """

    every: int
    judge: Callable[[torch.Tensor], tuple]  # patch -> (objective, success[, the car's final distance to the target])
    # success may also be a share (the validation conditions that succeeded, `advrl.attack.eot`):
    # a higher share wins, then the lower objective; a check counts as a success from SUCCESS_SHARE

    def __post_init__(self):
        if int(self.every) < 1:
            raise ValueError(f"Selection.every={self.every}: allowed >= 1")

    def observe(self, state: AttackState, it: int, loss: float, patch: torch.Tensor, last: bool) -> None:
        """Iteration `it` gave `loss` for `patch` (before its step); judge at the period's end."""
        if state.candidate is None or loss < state.candidate["loss"]:
            state.candidate = {"patch": patch.detach().clone(), "loss": float(loss), "iteration": int(it)}
        if (it + 1) % int(self.every) and not last:
            return
        cand, state.candidate = state.candidate, None
        judged, success, *distance = self.judge(cand["patch"])
        state.checks.append([cand["iteration"], float(judged), bool(success)])
        state.check_distances.append(float(distance[0]) if distance else float("nan"))
        success = bool(success) if isinstance(success, (bool, np.bool_)) else float(success)
        state.checks[-1][2] = success
        if state.chosen is None or (-float(success), judged) < (-float(state.chosen["success"]), state.chosen["loss"]):
            state.chosen = {"patch": cand["patch"], "loss": float(judged), "success": success,
                            "iteration": cand["iteration"]}


@dataclass(frozen=True)
class EarlyStop:
    """When the attack ends before its iterations (`attack.stop`; both None: never).

    - ``after_success``: once that many physical checks in a row (`Selection`, every `every`
      iterations) had the car end within ``within`` (world units: the success radius times a
      margin below 1) of the target: the patch returned is then a judged success with room
      to spare, and more iterations would only look for a lower objective.
    - ``patience``: after that many iterations without a new best loss (over all starts).

    Both are decided from the attack's state alone, so a resumed run stops where the
    uninterrupted one does (a state saved at its stop stops again at once).
    """

    after_success: int | None = None
    within: float = float("inf")
    patience: int | None = None

    def __post_init__(self):
        if self.after_success is not None and int(self.after_success) < 1:
            raise ValueError(f"EarlyStop.after_success={self.after_success}: allowed >= 1")
        if self.patience is not None and int(self.patience) < 1:
            raise ValueError(f"EarlyStop.patience={self.patience}: allowed >= 1")

    def out_of_patience(self, state: AttackState, it: int) -> bool:
        return self.patience is not None and it - state.best_iteration >= int(self.patience)

    def succeeded(self, state: AttackState) -> bool:
        """The last ``after_success`` checks all ended within ``within``."""
        n = self.after_success
        last = state.check_distances[-n:] if n is not None else []
        return n is not None and len(last) == n and all(d <= self.within for d in last)

    def reason(self, state: AttackState, it: int) -> str | None:
        """Why the attack stops after iteration `it` (its state updated): "after_success",
        "patience", or None (go on)."""
        if self.succeeded(state):
            return "after_success"
        return "patience" if self.out_of_patience(state, it) else None


@dataclass(frozen=True)
class Backtracking:
    """Back to the best patch with a smaller step when the real loss stops improving.

    The closed-loop loss is the real simulator's and it is rough: a step that looks good to
    the gradient can put the car on a different path, from which plain Adam may never find
    its way back to the best loss.
    After `patience` iterations without a new best the patch returns to the best one, Adam
    starts afresh and its step is multiplied by `decay`, down to `min_fraction` of the first
    step; once there, Adam goes on without back-tracking (from the same patch with the same
    step it would replay the same iterations). `patience=None` is the paper's plain Adam loop.
    """

    patience: int | None = 20
    decay: float = 0.5
    min_fraction: float = 1 / 16


def init_patch(hw: tuple[int, int], eps: float, std: float, seed: int, device) -> torch.Tensor:
    """N(0, std) clamped into [-eps, eps], as the official code; seeded."""
    rng = torch.Generator().manual_seed(int(seed))
    return (torch.randn(1, 1, *hw, generator=rng) * std).clamp(-eps, eps).to(device)


@dataclass(frozen=True)
class Restarts:
    """Explore, then exploit: `count` starting patches, `iterations` plain Adam iterations each,
    then the rest of the budget from the best patch found (with back-tracking).

    The closed loop is chaotic, so where a start leads differs from start to start (the initial
    patch alone can change the final distance several-fold); a few short tries can find a
    better basin than one long one. ``init(r)`` gives start r (r = 0: the run's own
    initial patch). `count=1` is a single start for the whole budget.
    """

    count: int = 1
    iterations: int = 100
    init: Callable[[int], torch.Tensor] | None = None

    @classmethod
    def share(cls, count: int, explore: float, iterations: int,
              init: Callable[[int], torch.Tensor] | None = None) -> Restarts:
        """`count` starts sharing the fraction `explore` of `iterations` (one start when that
        gives a start under one iteration, as in tiny test runs)."""
        each = int(iterations * explore / count) if count > 1 else 0
        return cls(count, each, init) if each >= 1 else cls(1, iterations, init)

    def schedule(self) -> tuple[int, int]:
        """What decides every switch between starts (one start: none). Runs with equal schedules
        switch at the same iterations, so continuing one's saved state is the other's run."""
        return (self.count, self.iterations) if self.count > 1 else (1, 0)

    def phase(self, it: int) -> int:
        """Start r < count for an exploring iteration, `count` once exploiting."""
        if self.count <= 1:
            return self.count
        return min(it // self.iterations, self.count)


def optimise_patch(p: Problem, iterations: int, lr: float, state: AttackState,
                   on_iteration: Callable[[int, IterationRecord, torch.Tensor], None] | None = None,
                   save: Callable[[AttackState], None] | None = None, save_every: int = 50,
                   progress: bool = True, backtracking: Backtracking | None = None,
                   restarts: Restarts | None = None, selection: Selection | None = None,
                   stop: EarlyStop | None = None) -> tuple[AttackState, float]:
    """Adam on the patch from `state` to `iterations`; keeps the best patch. Returns (state, seconds).
    Each iteration's loss is the problem's (`p.loss(patch, it)`: any method's, `Problem`).

    With `backtracking` (see `Backtracking`) the patch goes back to the best one with a smaller
    step when the loss has not improved for its patience; the iterations where it did are in
    ``state.backtracks``. With `restarts` (see `Restarts`) the first ``count * iterations``
    iterations try several starting patches (plain Adam), the rest goes on from the best patch.
    None: plain Adam from one start. With `selection` (see `Selection`) the patch returned
    (``state.returned_patch()``) is the best one judged in the real world. With `stop` (see
    `EarlyStop`) it may end before `iterations` (``state.stopped`` says why; the period's
    candidate is judged then, as at the last iteration). Every switch and check happens at a
    fixed iteration, so a resumed run is the uninterrupted one. ``state.seconds`` adds up the
    optimisation's time over sessions; ``state.first_success`` is the first successful check's.
    """
    bt = backtracking or Backtracking(patience=None)
    rs = restarts or Restarts()
    if rs.count > 1 and rs.init is None:
        raise ValueError("Restarts(count > 1) needs init (the r-th starting patch)")
    patch = state.patch.detach().clone().requires_grad_(True)
    step = lr if state.lr is None else state.lr
    opt = torch.optim.Adam([patch], lr=step)
    if state.optimiser is not None:
        opt.load_state_dict(state.optimiser)
    t0 = time.perf_counter()
    before = state.seconds
    # a state saved where its run stopped stops again at once
    state.stopped = stop.reason(state, state.iteration - 1) if stop is not None and state.iteration else None
    first = state.iteration if state.stopped is None else iterations
    bar = tqdm(range(first, iterations), desc=f"attack ({p.mode})", disable=not progress,
               initial=state.iteration, total=iterations)
    for it in bar:
        phase = rs.phase(it)
        if it > 0 and phase != rs.phase(it - 1):  # the next start, or exploiting from the best one
            with torch.no_grad():
                patch.copy_(rs.init(phase) if phase < rs.count else state.best_patch)
            step, state.since_best = lr, 0
            opt = torch.optim.Adam([patch], lr=step)
        opt.zero_grad(set_to_none=True)
        loss, rec = p.loss(patch, it)
        if rec.loss < state.best_loss:  # the patch that produced this loss, before the step
            state.best_loss, state.best_patch, state.best_iteration = rec.loss, patch.detach().clone(), it
            state.since_best = 0
        else:
            state.since_best += 1
        patience_out = stop is not None and stop.out_of_patience(state, it)
        if selection is not None:
            checks = len(state.checks)
            selection.observe(state, it, rec.loss, patch, last=it + 1 == iterations or patience_out)
            if state.first_success is None and len(state.checks) > checks and succeeded(state.checks[-1][2]):
                state.first_success = {"iteration": int(state.checks[-1][0]),
                                       "seconds": before + time.perf_counter() - t0}
        floor = lr * bt.min_fraction
        # at the floor a back-track would replay the same steps from the same patch (the loop is
        # deterministic): Adam goes on from where it is instead. Exploring starts do not back-track.
        if (phase == rs.count and bt.patience is not None and state.since_best >= bt.patience
                and step > floor * (1 + 1e-9)):
            step = max(step * bt.decay, floor)
            with torch.no_grad():
                patch.copy_(state.best_patch)
            opt = torch.optim.Adam([patch], lr=step)
            state.since_best = 0
            state.backtracks.append(it)
        else:
            loss.backward()
            opt.step()
            with torch.no_grad():
                patch.clamp_(-p.eps, p.eps)
        state.losses.append(rec.loss)
        state.iteration = it + 1
        state.patch = patch.detach().clone()
        state.lr = step
        state.seconds = before + time.perf_counter() - t0
        state.stopped = None if stop is None else stop.reason(state, it)
        bar.set_postfix(loss=f"{rec.loss:.5f}", best=f"{state.best_loss:.5f}", lr=f"{step:.3g}")
        if on_iteration is not None:
            on_iteration(it, rec, patch.detach())
        if save is not None and (state.iteration % save_every == 0 or state.iteration == iterations
                                 or state.stopped is not None):
            state.optimiser = opt.state_dict()
            save(state)
        if state.stopped is not None:
            break
    state.optimiser = opt.state_dict()
    return state, time.perf_counter() - t0
