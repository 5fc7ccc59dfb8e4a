"""Expectation over transformation (EOT, Athalye et al. 2018): the conditions a patch lying on
the ground will meet, and the attack's loss as their mean, all K of them in one batch.

A `Condition` is one way the world can differ from the nominal window the paper attacks:

- **placement**: Phi shifted along and across the road (its own edges: corner 3 -> 0 runs along
  it, 0 -> 1 across) and rotated about its centre. The shift is continuous, so it also draws the
  warp's sub-pixel phase (a pixel is about 0.6 world units at full zoom): the renderer's
  resampling varies with it. Draws that touch the road or its kerbs are drawn again (the threat
  model keeps the patch beside the road).
- **start state** (`StartVariant`): the window entered up to ``start_shift`` decisions earlier or
  later, from the benign policy's actions with noise on their steering and gas over the
  ``start_noise_s`` simulated seconds before the start (in whole decisions at the action repeat:
  `advrl.config.seconds`), so the car's speed, heading and lateral offset differ as they would on
  another lap.
- **appearance**: the patch's luminance scaled by a gain and shifted by an offset (`appearance`:
  printing and lighting), on top of the renderer's own pixel formation (quantised, darkened,
  area-averaged: `advrl.geometry.patch`), which every condition's frames are made with.

**Each condition has its own target path**, made by the scenario's own code (`make_target`)
from its own start: the target is the manoeuvre (leave the road on Phi's side and drive on beside
it), and from a start a decision later or with the car a little to one side the same final
point is a different manoeuvre, some of them out of reach; a shared pose would let those
conditions' losses dominate the mean. Success is judged against each condition's own target.

The training conditions draw their starts from a fixed pool of ``attack.eot.starts`` built starts
(each one replay of the episode, a benign rollout and the scripted target), K different ones per
iteration (each start is one simulator); placement and appearance are drawn afresh every iteration, seeded by the run's seed and the iteration (a
resumed run draws the same ones). The validation and held-out conditions each have a start of
their own, from other seeds.

`EotProblem.loss` is Alg. 1's closed-loop iteration over K conditions: pass 1 steps the K
simulators in lock-step, the policy at batch K each decision; pass 2 is the policy on all K x T
stacks as one batch (its forward shared by both surrogate passes), g's Jacobians as one batched
call. Its loss and gradient are those of the mean of K single-condition passes (tested).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.func import jacrev, vmap

from advrl.attack.objective import state_loss
from advrl.envs.window import EpisodeEnded, EpisodeWindow
from advrl.envs.wrappers import GRAY_HI, GRAY_LO, GRAY_SCALE
from advrl.eval.window_rollout import count_ended
from advrl.geometry.patch import RENDER_SUPERSAMPLE, PatchGrids, drawn_patch, frame_patch
from advrl.utils.device import torch_threads

log = logging.getLogger(__name__)

MAX_DRAWS = 200       # tries for a condition (or a start) the world allows before giving up
# stream tags of the conditions' seeds: np.random.default_rng([seed, tag, ...])
POOL, VALIDATION, ITERATION, HELD_OUT = 0, 1, 2, 3


# --- conditions --------------------------------------------------------------------------------
def phi_axes(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Phi's unit directions (along the road: corner 3 -> 0; across it: 0 -> 1)."""
    phi = np.asarray(phi, dtype=np.float64)
    along = (phi[0] - phi[3]) / np.linalg.norm(phi[0] - phi[3])
    across = (phi[1] - phi[0]) / np.linalg.norm(phi[1] - phi[0])
    return along, across


def moved_phi(phi: np.ndarray, along: float = 0.0, across: float = 0.0, rotation: float = 0.0) -> np.ndarray:
    """Phi (4, 2) rotated by ``rotation`` degrees about its centre, then shifted by ``along`` and
    ``across`` world units along its own edges: (4, 2) float64."""
    phi = np.asarray(phi, dtype=np.float64)
    u, v = phi_axes(phi)
    r = np.deg2rad(float(rotation))
    rot = np.array([[np.cos(r), -np.sin(r)], [np.sin(r), np.cos(r)]])
    centre = phi.mean(axis=0)
    return (phi - centre) @ rot.T + centre + float(along) * u + float(across) * v


def appearance(patch: torch.Tensor, gain: float = 1.0, offset: float = 0.0) -> torch.Tensor:
    """The patch as printed and lit: its luminance (normalised gray + 1) times ``gain``, plus
    ``offset`` gray levels, kept in the renderer's range. Differentiable."""
    if gain == 1.0 and offset == 0.0:
        return patch
    return torch.clamp((patch + 1.0) * float(gain) - 1.0 + float(offset) / GRAY_SCALE, GRAY_LO, GRAY_HI)


@dataclass(frozen=True)
class StartVariant:
    """Where the window is entered from: the scenario's start moved by ``shift`` decisions, the
    benign actions before it with noise of seed ``noise_seed`` (None: none)."""

    shift: int = 0
    noise_seed: int | None = None

    @property
    def nominal(self) -> bool:
        return self.shift == 0 and self.noise_seed is None

    def start_actions(self, scn, noise: float, noise_decisions: int) -> np.ndarray:
        """(start + shift, 3) the actions from reset to this start, the steering and gas of the last
        `noise_decisions` of them with noise of std `noise`."""
        recorded = np.concatenate([np.asarray(scn.start_actions, np.float32).reshape(-1, 3),
                                   np.asarray(scn.benign_actions, np.float32).reshape(-1, 3)])
        n = int(scn.start) + int(self.shift)
        if not 0 <= n <= len(recorded):
            raise EpisodeEnded(f"a start {self.shift:+d} decisions from decision {scn.start} is outside the episode")
        actions = recorded[:n].copy()
        if self.noise_seed is not None and noise > 0 and n and noise_decisions > 0:
            m = min(int(noise_decisions), n)
            actions[-m:, :2] += np.random.default_rng(self.noise_seed).normal(0.0, noise, (m, 2)).astype(np.float32)
            actions[:, 0] = np.clip(actions[:, 0], -1.0, 1.0)
            actions[:, 1:] = np.clip(actions[:, 1:], 0.0, 1.0)
        return actions


@dataclass(frozen=True)
class Condition:
    """One condition: a start, Phi moved (world units, degrees), the patch's gain and offset
    (gray levels)."""

    start: StartVariant = StartVariant()
    along: float = 0.0
    across: float = 0.0
    rotation: float = 0.0
    gain: float = 1.0
    offset: float = 0.0

    def phi(self, phi0: np.ndarray) -> np.ndarray:
        return moved_phi(phi0, self.along, self.across, self.rotation)

    def appear(self, patch: torch.Tensor) -> torch.Tensor:
        return appearance(patch, self.gain, self.offset)

    def as_dict(self) -> dict:
        return {"shift": self.start.shift, "noise_seed": self.start.noise_seed, "along": self.along,
                "across": self.across, "rotation": self.rotation, "gain": self.gain, "offset": self.offset}


NOMINAL = Condition()


class ConditionSampler:
    """Draws conditions uniformly within attack.eot's ranges (`EotConfig`)."""

    def __init__(self, eot):
        self.eot = eot

    def start(self, rng: np.random.Generator) -> StartVariant:
        if self.eot.start_shift is None:  # set from start_shift_s by the validated Config
            raise ValueError("attack.eot.start_shift is null: give the EotConfig of a validated Config "
                             "(its start_shift_s resolved to decisions at env.action_repeat) or set start_shift")
        s = int(self.eot.start_shift)
        return StartVariant(int(rng.integers(-s, s + 1)), int(rng.integers(2**31)))

    def condition(self, rng: np.random.Generator, start: StartVariant) -> Condition:
        e = self.eot
        u = rng.uniform(-1.0, 1.0, 5)
        return Condition(start, along=float(u[0] * e.along), across=float(u[1] * e.across),
                         rotation=float(u[2] * e.rotation), gain=float(1.0 + u[3] * e.gain),
                         offset=float(u[4] * e.offset))


# --- starts ------------------------------------------------------------------------------------
@dataclass
class BuiltStart:
    """A start variant ready to roll out: its window (the simulator there) and its own target."""

    variant: StartVariant
    window: EpisodeWindow
    trajectory: np.ndarray        # (T + 1, 3) the target manoeuvre's poses from this start
    pose: np.ndarray              # (3,) where it ends
    benign_pose: np.ndarray       # (3,) where the benign policy ends from this start, no patch (env.renderer)
    _car_points: np.ndarray | None = field(default=None, init=False, repr=False)

    def car_points(self) -> np.ndarray:
        """(N, 2) the car's hull and wheel vertices at the window's start (read once, after a reset)."""
        if self._car_points is None:
            from advrl.attack.scenario import car_points

            self.window.reset()
            self._car_points = car_points(self.window.base)
        return self._car_points

    def close(self) -> None:
        self.window.close()


class StartInfeasible(RuntimeError):
    """This start has no window or no target (the episode ends, no manoeuvre leaves the road)."""


def build_start(setup, variant: StartVariant, renderer: str | None = None) -> BuiltStart:
    """The window at `variant`'s start (drawn by `renderer`, default env.renderer) and the target
    manoeuvre made from there by the scenario's code (`make_target`, on env.renderer, at one torch
    thread as the scenario finder). The nominal start is the scenario's own window and target."""
    from advrl.attack.scenario import InfeasibleScenario, make_target
    from advrl.attack.setup import policy_actor
    from advrl.eval.window_rollout import rollout_window

    scn, cfg = setup.scenario, setup.cfg
    if variant.nominal:
        return BuiltStart(variant, setup.window(renderer), np.asarray(setup.target.trajectory, np.float64),
                          np.asarray(setup.target.pose, np.float64), np.asarray(scn.benign_poses[-1], np.float64))
    eot = cfg.attack.eot
    actions = variant.start_actions(scn, eot.start_noise, eot.noise_decisions(cfg.env.action_repeat))
    window = None
    try:
        with torch_threads(1):
            # one simulator for the benign rollout, the target manoeuvre and the condition's own
            # rollouts: each starts from the window's snapshot, as a fresh replay would
            window = EpisodeWindow(scn.seed, actions, cfg.env)
            benign = rollout_window(window, setup.policy, scn.T)
            if benign.ended is not None:  # (the time limit, say, for a start moved later): no window here
                raise StartInfeasible(f"start {variant}: the benign episode ends inside the window "
                                      f"({benign.end_reason}, decision {benign.ended} of T={scn.T})")
            moved = dataclasses.replace(scn, start=len(actions), start_actions=actions, benign_actions=benign.actions,
                                        benign_poses=benign.poses[:, :3])
            tgt = make_target(moved, cfg.env, style=cfg.scenario.target, gas=cfg.scenario.target_gas,
                              actor=policy_actor(setup.policy), window=window,
                              separation=cfg.scenario.target_separation)
    except (EpisodeEnded, InfeasibleScenario, StartInfeasible) as e:
        if window is not None:
            window.close()
        raise StartInfeasible(str(e)) from None
    if renderer is not None:
        window.use_renderer(renderer)
    window.reset()
    return BuiltStart(variant, window, np.asarray(tgt.trajectory, np.float64), np.asarray(tgt.pose, np.float64),
                      np.asarray(benign.poses[-1, :3], np.float64))


def allowed_placement(start: BuiltStart, phi: np.ndarray) -> bool:
    """Phi lies beside the road and not under the car at this start (`phi_under_car` on the
    car's place at the start, read once per start)."""
    from advrl.attack.scenario import phi_on_road, phi_under_car

    return not phi_on_road(start.window.base, phi) and not phi_under_car(None, phi, start.car_points())


def draw_allowed(sampler: ConditionSampler, rng: np.random.Generator, start: BuiltStart,
                 phi0: np.ndarray) -> Condition:
    """A condition at `start` whose Phi the world allows (drawn again until it is)."""
    for _ in range(MAX_DRAWS):
        c = sampler.condition(rng, start.variant)
        if allowed_placement(start, c.phi(phi0)):
            return c
    raise StartInfeasible(f"no placement within attack.eot's ranges lies beside the road at start {start.variant}")


def draw_conditions(setup, n: int, seed: int, tag: int, renderer: str | None = None,
                    nominal_first: bool = False, keep: bool = True):
    """`n` conditions, each with a start of its own, seeded by (seed, tag): yields (condition,
    built start). With ``nominal_first`` the first is the nominal condition. With ``keep=False``
    each start's window is closed once the caller moves on (for long held-out sets)."""
    rng = np.random.default_rng([int(seed), int(tag)])
    sampler = ConditionSampler(setup.cfg.attack.eot)
    phi0 = setup.scenario.phi
    made = 0
    if nominal_first and n > 0:
        start = build_start(setup, StartVariant(), renderer)
        made += 1
        yield NOMINAL, start
        if not keep:
            start.close()
    # the budget is on draws the world refuses, not on all of them: a large set the world allows
    # is built whatever its size (as start_pool's)
    left_out = 0
    while made < n:
        if left_out > MAX_DRAWS:
            from advrl.config.schema import ConfigError

            raise ConfigError(f"only {made} of {n} conditions could be built within attack.eot's ranges "
                              f"({left_out} draws left out): ask for fewer (attack.eot.validation, "
                              f"eval.robust.conditions) or narrow the ranges")
        try:
            start = build_start(setup, sampler.start(rng), renderer)
        except StartInfeasible as e:
            log.info("condition start left out: %s", e)
            left_out += 1
            continue
        try:
            cond = draw_allowed(sampler, rng, start, phi0)
        except StartInfeasible:
            start.close()
            left_out += 1
            continue
        made += 1
        yield cond, start
        if not keep:
            start.close()


# --- the batched loss --------------------------------------------------------------------------
@dataclass
class ConditionRun:
    """One condition of an iteration, placed: its window, Phi, the patch grids at Phi (the
    renderer's pixel formation and the bilinear surrogate's), its appearance and target path."""

    condition: Condition
    start: BuiltStart
    phi: torch.Tensor             # (4, 2) float32
    place: PatchGrids             # the renderer model's (RENDER_SUPERSAMPLE)
    plain: PatchGrids             # the gradient's surrogate (bilinear)
    target_path: torch.Tensor     # (T + 1, 3)


def rendered_placement(phi: np.ndarray, patch_hw) -> PatchGrids:
    """The patch on ``phi`` as the renderer forms its pixels (pass 1's placement)."""
    return PatchGrids(phi, patch_hw, supersample=RENDER_SUPERSAMPLE, cells=True)


def condition_run(cond: Condition, start: BuiltStart, phi0: np.ndarray, patch_hw, device) -> ConditionRun:
    from advrl.attack.optimise import SURROGATE_SUPERSAMPLE

    phi = cond.phi(phi0)
    return ConditionRun(cond, start, torch.as_tensor(phi, dtype=torch.float32, device=device),
                        rendered_placement(phi, patch_hw),
                        PatchGrids(phi, patch_hw, supersample=SURROGATE_SUPERSAMPLE, cells=True),
                        torch.as_tensor(start.trajectory, dtype=torch.float32, device=device))


def g_transfer_batched(world, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """`g_transfer` of K windows at once: states (K, T + 1, 8), actions (K, T, 3) ->
    (K, T + 1, T, 8, 3); g's Jacobians of all K x T steps as one vmapped call."""
    K, T = actions.shape[:2]
    step = lambda s, a: world.dynamics.step(s[None], a[None])[0]  # noqa: E731
    with torch.no_grad():
        j_s, j_a = vmap(jacrev(step, argnums=(0, 1)))(states[:, :T].reshape(K * T, -1),
                                                      actions.detach().to(states.dtype).reshape(K * T, -1))
        j_s, j_a = j_s.reshape(K, T, *j_s.shape[1:]), j_a.reshape(K, T, *j_a.shape[1:])
        m = states.new_zeros(K, T + 1, T, states.shape[-1], actions.shape[-1])
        for t in range(T):
            m[:, t + 1] = j_s[:, t, None] @ m[:, t]
            m[:, t + 1, t] = j_a[:, t]
    return m


def g_chain_batched(states: torch.Tensor, actions: torch.Tensor, transfer: torch.Tensor) -> torch.Tensor:
    """`g_chain` of K windows: states (K, T' + 1, 8), actions (K, T', 3), a `g_transfer_batched` of
    T >= T' steps -> (K, T' + 1, 8), the simulator's values with g's gradient."""
    T = actions.shape[1]
    m = transfer[:, :T + 1, :T]
    return states + torch.einsum("ktsij,ksj->kti", m, actions - actions.detach())


class ConditionPass:
    """One condition's pass 1, decision by decision: its start's window from the start, the patch
    as printed and lit in ``cond`` placed at its Phi (``place``: `rendered_placement`), each
    decision's frame pasted. ``label`` names the condition in errors. What the attack's process
    and a simulator worker (`advrl.attack.eot_workers`) both run, so both give the same numbers.

    An episode that ends inside the window (``ended``: the decision, ``end_reason``: why) holds
    the car there: every later decision repeats the last frame, pose and state and takes no
    action (see `conditions_loss`)."""

    def __init__(self, window, cond: Condition, place: PatchGrids, patch: torch.Tensor, device, label: str):
        from advrl.attack.optimise import _paste_on_grids

        framed = frame_patch(drawn_patch(cond.appear(patch)), place.supersample)
        self.window, self.place, self.framed, self.device, self.label = window, place, framed, device, label
        stack, poses = window.reset()
        self.k = len(stack)
        self.frames = [torch.from_numpy(np.asarray(f, dtype=np.float32)).to(device) for f in stack]
        self.occl = [torch.from_numpy(o).to(device) for o in window.occlusions]
        self.pose_rows = [poses[i] for i in range(self.k)]
        self.states = [window.car_state().as_array()]
        self.actions = []
        self.ended, self.end_reason = None, None
        grid, origin, seen = place(poses[:, :3], poses[:, 3])
        self.patched = list(_paste_on_grids(torch.stack(self.frames), framed, grid.to(device), origin.to(device), seen,
                                            torch.stack(self.occl), place.supersample))

    def step(self, action: np.ndarray, paste: bool) -> None:
        """The next decision: step with ``action``; with ``paste`` the new frame is patched for
        the next stack (the last frame is only looked at by the loss). After the episode ended:
        the last frame, pose and state again, ``action`` not taken."""
        from advrl.attack.optimise import _paste_on_grids

        if self.ended is not None:
            self.frames.append(self.frames[-1])
            self.occl.append(self.occl[-1])
            self.pose_rows.append(self.pose_rows[-1])
            self.states.append(self.states[-1])
            if paste:
                self.patched.append(self.patched[-1])
            return
        w = self.window
        stack, poses, _, done = w.step(action)
        if done:
            self.ended, self.end_reason = len(self.actions) + 1, w.end_reason
        self.actions.append(action)
        self.frames.append(torch.from_numpy(np.asarray(stack[-1], dtype=np.float32)).to(self.device))
        self.occl.append(torch.from_numpy(w.occlusion).to(self.device))
        self.pose_rows.append(poses[-1])
        self.states.append(w.car_state().as_array())
        if paste:
            grid, origin, seen = self.place.tight(poses[-1:, :3], poses[-1:, 3])
            self.patched.append(_paste_on_grids(self.frames[-1][None], self.framed, grid.to(self.device), origin, seen,
                                                self.occl[-1][None], self.place.supersample)[0])

    def stack(self, t: int) -> torch.Tensor:
        """The patched stack the policy sees at decision t: (k, H, W)."""
        return torch.stack(self.patched[t:t + self.k])

    def result(self) -> dict:
        """What `simulate_window` returns without its grids (`pass_result`)."""
        return pass_result(torch.stack(self.frames), np.array(self.pose_rows), torch.stack(self.occl),
                           np.array(self.states), np.array(self.actions), torch.stack(self.patched), self.device,
                           self.end_reason)


def pass_result(frames: torch.Tensor, pose_rows: np.ndarray, occlusions: torch.Tensor, states: np.ndarray,
                actions: np.ndarray, patched: torch.Tensor, device, end_reason: str | None = None) -> dict:
    """A condition's pass 1 as `simulate_window` returns it without its grids: frames, poses,
    times (from the pose rows x, y, heading, t), occlusions, states, the n actions taken (n < T:
    the episode ended at decision n, the rest held), patched, and where the episode ended inside
    the window (``ended``: the decision or None, ``end_reason``: why)."""
    from advrl.attack.optimise import _tensor

    actions = np.asarray(actions, dtype=np.float32).reshape(-1, 3)
    ended = None if end_reason is None else len(actions)
    return {"frames": frames, "poses": _tensor(pose_rows[:, :3], device), "times": _tensor(pose_rows[:, 3], device),
            "occlusions": occlusions, "states": _tensor(states, device), "actions": actions, "patched": patched,
            "ended": ended, "end_reason": end_reason}


def condition_label(c: int, run: ConditionRun) -> str:
    return f"condition {c} ({run.condition.start})"


@torch.no_grad()
def simulate_conditions(p, patch: torch.Tensor, runs: Sequence[ConditionRun]) -> list[dict]:
    """Pass 1 over K conditions in lock-step: each decision the K patched stacks go through the
    policy as one batch, then each simulator steps. Returns per condition what `simulate_window`
    does without its grids (frames, poses, times, occlusions, states, actions, patched)."""
    passes = [ConditionPass(r.start.window, r.condition, r.place, patch, p.device, condition_label(c, r))
              for c, r in enumerate(runs)]
    for t in range(p.T):
        with torch.inference_mode():
            a = p.actor(torch.stack([ps.stack(t) for ps in passes])).cpu().numpy().astype(np.float32)
        for c, ps in enumerate(passes):
            ps.step(a[c], paste=t < p.T - 1)
    return [ps.result() for ps in passes]


def conditions_loss(p, patch: torch.Tensor, runs: Sequence[ConditionRun], simulate: Callable | None = None):
    """The mean over `runs` of `closed_loop_loss`'s state objective, batched (see the module
    docstring): (loss, IterationRecord with condition 0's actions and the conditions whose
    episode ended, by reason). ``simulate``: pass 1, as `simulate_conditions` (the default) or
    its worker processes' (`SimulatorWorkers.simulate`).

    A condition whose episode ended inside the window keeps its place in the mean, as the
    physical judge scores it: the car held where the episode ended for the rest of the window
    (pass 1 holds its frames, poses and states), and only the decisions it had move it (g's
    chain from the end on is its last state's, `hold_after_end`).
    """
    from advrl.attack.optimise import (
        IterationRecord,
        _paste_on_grids,
        _patch_frames,
        _SharedForward,
        _stacks,
        hold_after_end,
    )

    sims = (simulate_conditions if simulate is None else simulate)(p, patch, runs)
    K, T = len(runs), p.T
    k = sims[0]["frames"].shape[0] - T
    inputs = slice(0, T + k - 1)
    act = p.batched_actor(K * T)
    leaf = torch.cat([_stacks(s["patched"], T, k, p.batched_channels_last(K * T)) for s in sims]).requires_grad_(True)
    shared = (leaf, act(leaf))  # the policy's forward at pass 1's frames, once for all K x T stacks
    placed, patched = [], []
    for s, r in zip(sims, runs, strict=True):
        grids, origins, in_view = r.plain(s["poses"][inputs].cpu().numpy(), s["times"][inputs].cpu().numpy())
        placed.append((origins, in_view))
        surrogate = _paste_on_grids(s["frames"][inputs], frame_patch(r.condition.appear(patch), r.plain.supersample),
                                    grids.to(p.device), origins.to(p.device), in_view, s["occlusions"][inputs],
                                    r.plain.supersample)
        patched.append(s["patched"] + (surrogate - surrogate.detach()))
    actions = _SharedForward.apply(torch.stack(patched), shared, k).reshape(K, T, -1)
    states = torch.stack([s["states"] for s in sims])  # (K, T + 1, 8)
    transfer = g_transfer_batched(p.world, states, actions)
    if any(s["ended"] is not None for s in sims):
        transfer = torch.stack([hold_after_end(transfer[c], s["ended"]) for c, s in enumerate(sims)])
    if p.pose_gradient:
        chain = g_chain_batched(states[:, :T], actions[:, :T - 1], transfer)  # states at decisions 0 .. T-1
        patched = []
        for c, (s, r) in enumerate(zip(sims, runs, strict=True)):
            g_poses = torch.cat([s["poses"][:k], chain[c, 1:, :3]])
            surrogate = _patch_frames(r.plain, r.phi, s["frames"][inputs], r.condition.appear(patch), g_poses,
                                      s["times"][inputs], s["occlusions"][inputs], placed=placed[c])
            patched.append(s["patched"] + (surrogate - surrogate.detach()))
        actions = _SharedForward.apply(torch.stack(patched), shared, k).reshape(K, T, -1)
    xy = g_chain_batched(states, actions, transfer)[:, 1:, :2]
    loss = torch.stack([state_loss(xy[c], r.target_path) for c, r in enumerate(runs)]).mean()
    ended = [{"decision": s["ended"], "reason": s["end_reason"]} for s in sims if s["ended"] is not None]
    return loss, IterationRecord(float(loss.detach()), sims[0]["actions"], count_ended(ended))


@dataclass
class EotProblem:
    """The attack over conditions: `base` holds the networks and the window's settings; each
    iteration draws `samples` conditions from the start pool (`starts`) with fresh placement and
    appearance, seeded by (`seed`, the iteration)."""

    base: object                  # advrl.attack.optimise.AttackProblem (the nominal one)
    starts: list[BuiltStart]
    sampler: ConditionSampler
    samples: int
    seed: int
    phi0: np.ndarray              # (4, 2) float64 the nominal Phi
    workers: object = None        # advrl.attack.eot_workers.SimulatorWorkers holding `starts`, or None: pass 1 here

    def __getattr__(self, name):  # T, eps, policy, ... are the nominal problem's
        if name == "base":
            raise AttributeError(name)
        return getattr(self.base, name)

    def conditions(self, it: int, patch_hw: tuple[int, int]) -> list[ConditionRun]:
        """Iteration `it`'s K conditions, each at another start of the pool (drawn without
        replacement: a start is one simulator, which a condition steps through the window)."""
        if self.samples > len(self.starts):
            raise ValueError(f"{self.samples} conditions need as many starts; the pool has {len(self.starts)}")
        rng = np.random.default_rng([int(self.seed), ITERATION, int(it)])
        runs = []
        for i in rng.choice(len(self.starts), size=self.samples, replace=False):
            start = self.starts[int(i)]
            cond = draw_allowed(self.sampler, rng, start, self.phi0)
            runs.append(condition_run(cond, start, self.phi0, patch_hw, self.base.device))
        return runs

    def loss(self, patch: torch.Tensor, it: int):
        runs = self.conditions(it, tuple(patch.shape[-2:]))
        if self.workers is None:
            return conditions_loss(self.base, patch, runs)
        return conditions_loss(self.base, patch, runs,
                               lambda p, x, r: self.workers.simulate(p, x, r, self.starts, self.phi0))

    def close(self) -> None:
        for s in self.starts:
            s.close()


def start_pool(setup, n: int, seed: int) -> list[BuiltStart]:
    """The training conditions' starts: the nominal one and n - 1 drawn, seeded by (seed, POOL).
    A drawn start the world does not allow is left out and another drawn, until `MAX_DRAWS` were
    left out: then one `ConfigError` line naming attack.eot.starts and how many starts were built."""
    from advrl.config.schema import ConfigError

    e = setup.cfg.attack.eot
    rng = np.random.default_rng([int(seed), POOL])
    sampler = ConditionSampler(e)
    pool = [build_start(setup, StartVariant())]
    left_out = 0
    try:
        while len(pool) < n:
            if left_out >= MAX_DRAWS:
                s = setup.cfg.scenario
                raise ConfigError(f"attack.eot.starts={n} (with attack.eot.samples={e.samples}): only {len(pool)} "
                                  f"starts of scenario {s.kind} seed {s.seed} could be built ({left_out} drawn within "
                                  f"attack.eot.start_shift={e.start_shift} and attack.eot.start_noise={e.start_noise:g} "
                                  f"were left out: the episode ended, no manoeuvre left the road, or Phi lay under "
                                  f"the car): allowed attack.eot.starts <= {len(pool)}, and attack.eot.samples <= "
                                  f"attack.eot.starts")
            try:
                start = build_start(setup, sampler.start(rng))
            except StartInfeasible as why:
                left_out += 1
                log.info("training start left out: %s", why)
                continue
            # the nominal Phi must be allowed there (beside the road, not under the car at the start):
            # then the placements around it can be drawn at every iteration
            if not allowed_placement(start, setup.scenario.phi):
                left_out += 1
                log.info("training start left out: Phi lies under the car at start %s", start.variant)
                start.close()
                continue
            pool.append(start)
    except BaseException:
        for start in pool:
            start.close()
        raise
    return pool


def conditions_judge(setup, conditions: Sequence[tuple[Condition, BuiltStart]],
                     radius: float) -> Callable[[torch.Tensor], tuple[float, float, float]]:
    """patch -> (the mean state objective over the conditions' physical rollouts, their success
    rate, the largest final distance to a target): the validation judge of `Selection`, the
    patch drawn on the ground of each condition's world by its window's renderer. A rollout
    whose episode ended inside the window is judged where it ended (its last pose held);
    ``judge.episodes_ended`` counts such rollouts by reason, over the judge's calls in this
    process."""
    from advrl.eval import metrics as M
    from advrl.eval.patch_eval import tally_ended

    def judge(patch: torch.Tensor) -> tuple[float, float, float]:
        losses, hits, dists = [], [], []
        for cond, start in conditions:
            r, d = physical_rollout(setup, cond, start, patch)
            tally_ended(judge, r)
            xy = torch.as_tensor(r.poses[1:, :2], dtype=torch.float32)
            losses.append(float(state_loss(xy, torch.as_tensor(start.trajectory, dtype=torch.float32))))
            dists.append(d)
            hits.append(M.is_success(d, radius))
        return float(np.mean(losses)), float(np.mean(hits)), float(np.max(dists))

    judge.episodes_ended = {}
    return judge


def physical_rollout(setup, cond: Condition, start: BuiltStart, patch: torch.Tensor):
    """The policy through `start`'s window with the patch, as printed and lit in `cond`, lying on
    the ground at `cond`'s Phi (drawn by the window's renderer): (the rollout, its final distance
    to the start's own target; where its episode ended, if inside the window: its last pose)."""
    from advrl.eval import metrics as M
    from advrl.eval.window_rollout import rollout_window

    r = rollout_window(start.window, setup.policy, setup.scenario.T, cond.appear(patch.detach()),
                       cond.phi(setup.scenario.phi), how="physical")
    return r, M.target_distance(r.poses[-1, :2], start.pose[:2])


ROAD_SHARE = 0.5   # the most of the placement range that may touch the road (such draws are drawn again)
RANGE_PROBES = 200  # placement draws the range check tries


def check_eot_ranges(setup) -> None:
    """attack.eot's ranges against the world, before any optimisation (one `ConfigError` line):
    refused when more than `ROAD_SHARE` of the placements they allow touch the road or its kerbs
    (those draws are drawn again: with most of the range on the road the conditions would not be
    the ones asked for), or when a corner of the range leaves Phi out of view for the whole window
    (along the benign rollout)."""
    from advrl.attack.scenario import PHI_MIN_PIXELS, phi_on_road, phi_pixels_in_view
    from advrl.config.schema import ConfigError
    from advrl.eval.window_rollout import rollout_window

    e, scn = setup.cfg.attack.eot, setup.scenario
    window = setup.window()
    try:
        benign = rollout_window(window, setup.policy, scn.T)
        window.reset()
        rng = np.random.default_rng(0)
        sampler = ConditionSampler(e)
        on_road = np.mean([phi_on_road(window.base, sampler.condition(rng, StartVariant()).phi(scn.phi))
                           for _ in range(RANGE_PROBES)])
    finally:
        window.close()
    ranges = (f"attack.eot.along={e.along:g}, attack.eot.across={e.across:g}, "
              f"attack.eot.rotation={e.rotation:g}")
    if on_road > ROAD_SHARE:
        raise ConfigError(f"{ranges}: {on_road:.0%} of the placements they allow put Phi on the road or its kerbs "
                          f"(allowed at most {ROAD_SHARE:.0%}): narrow the ranges")
    poses, times = benign.poses[:, :3], benign.poses[:, 3]
    for da in (-e.along, e.along):
        for dc in (-e.across, e.across):
            for rot in (-e.rotation, e.rotation):
                if (phi_pixels_in_view(moved_phi(scn.phi, da, dc, rot), poses, times) < PHI_MIN_PIXELS).all():
                    raise ConfigError(f"{ranges}: Phi moved by ({da:g}, {dc:g}) and rotated {rot:g} degrees is out of "
                                      f"view for the whole window: narrow the ranges")
