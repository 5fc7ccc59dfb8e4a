"""Alg. 1's closed-loop iteration over K conditions: the one pass every closed-loop problem runs.

A run (`ConditionRun`) is one world the patch meets in an iteration: the simulator window at its
start, Phi there with the patch's placement, the patch's appearance (`advrl.envs.conditions`) and
the target path. The nominal attack (the paper's) is K = 1: the scenario's own window, Phi and
target, condition `NOMINAL` (`advrl.attack.optimise.AttackProblem`); attack.eot's is K drawn
conditions (`advrl.attack.eot.EotProblem`). One iteration, `closed_loop_loss`:

- **pass 1** (`simulate_conditions`, no gradient): the K simulators, restarted from their
  snapshots, stepped in lock-step with the detached actions; each decision the K patched stacks
  go through the policy as one batch, and each new frame is pasted as the renderer forms its
  pixels (`ConditionPass`). Simulator worker processes may step them instead, with the same
  numbers (`advrl.attack.eot_workers`).
- **pass 2** (the graph): the simulator's frames and poses do not depend on the gradient, so the
  policy runs on all K x T stacks as one batch, their values pass 1's and their gradient the
  bilinear composite's (``exact_gradient``: the renderer model's own, which costs most of an
  iteration), its forward shared by both surrogate passes (`_SharedForward`); g's Jacobians along
  the simulator's states are one batched call (`g_transfer`). With ``pose_gradient`` the poses
  that place the patch are ``true + g(s, a) - g(s, a).detach()`` along the chain of car states:
  the values stay the simulator's, and the gradient gains the path patch -> a_t -> g -> where the
  patch appears in the next frames -> a_{t+1} (one such hop; longer policy -> g -> policy chains
  would make the T policy calls sequential again). With ``view_gradient`` they are: each frame
  also carries how the whole view moves with the car state (the differentiable renderer's
  derivative, its value zero: `advrl.attack.view_gradient`), and the chain runs through every
  decision, a_t -> g -> the later frames -> the later actions -> g ... (`_recurrent_actions`);
  the values stay pass 1's.

The loss is the mean over the K runs of the state objective (the simulator's positions, g's
gradient), or, for the nominal run alone, Eq. 5's frame objective (the world model teacher-forced
on the real frames, only its LSTM state carried over). Its loss and gradient are those of the mean
of K single-run passes (tested); at K = 1 they are the nominal iteration's before the speed work
(`benchmarks/base_attack.py`) bit for bit (tested).

An episode that ends inside the window at decision n (the car off the playfield, the lap
complete) is scored as the physical judge scores it: the car held where it ended for the rest of
the window, and only the n decisions it had move it (`hold_after_end`): the patch is pushed away
from ending the episode off the target's path, never crashed on.

The patch is one (1, 1, h, w), shown by every frame, or one per decision (T, 1, h, w), the
digital upper bound's (`advrl.attack.digital`): decision t's patch on the frame its stack first
shows, pasted at Phi's place in that frame (`frame_rows`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.func import jacrev, vmap

from advrl.attack.problem import IterationRecord
from advrl.envs.conditions import Condition
from advrl.envs.window import EpisodeWindow
from advrl.eval.objective import frame_loss, state_loss, untargeted_loss
from advrl.eval.window_rollout import count_ended
from advrl.geometry.camera import camera_zoom
from advrl.geometry.patch import (
    GYMNASIUM_FILL_GROW,
    RENDER_SUPERSAMPLE,
    PatchGrids,
    cell_scale,
    composite_window,
    drawn_patch,
    frame_patch,
    patch_corners_pixels,
    sample_framed,
    warp_patch,
)

# The sub-samples per pixel side of the composite whose gradient pass 2 uses unless
# exact_gradient (its values are always the renderer model's, pass 1's).
SURROGATE_SUPERSAMPLE = 1


@dataclass
class ConditionRun:
    """One run of an iteration, placed: its condition, the simulator window at its start, Phi
    there, the patch's placement at Phi (the renderer's pixel formation and the bilinear
    surrogate's) and the target path."""

    condition: Condition
    window: EpisodeWindow         # the simulator at the run's start
    phi: torch.Tensor             # (4, 2) float32
    place: PatchGrids             # the renderer model's (RENDER_SUPERSAMPLE)
    plain: PatchGrids             # the gradient's surrogate (SURROGATE_SUPERSAMPLE)
    target_path: torch.Tensor | None  # (T + 1, 3) the target's x, y, heading (None: the frame objective's run)
    # the `advrl.attack.eot.BuiltStart` of the pool the run starts from (the simulator workers
    # hold the same pool); None: the nominal window
    start: object = None


def rendered_placement(phi: np.ndarray, patch_hw) -> PatchGrids:
    """The patch on ``phi`` as the renderer forms its pixels (pass 1's placement)."""
    return PatchGrids(phi, patch_hw, supersample=RENDER_SUPERSAMPLE, cells=True)


def surrogate_placement(phi: np.ndarray, patch_hw) -> PatchGrids:
    """The patch on ``phi`` as the bilinear composite places it (pass 2's gradient)."""
    return PatchGrids(phi, patch_hw, supersample=SURROGATE_SUPERSAMPLE, cells=True)


def g_transfer(world, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """g's chained Jacobians along the simulator's states of K windows: states (K, T + 1, 8),
    actions (K, T, 3) -> (K, T + 1, T, 8, 3), no gradient.

    ``M[c, t, s] = d s_t / d a_s`` for window c's chain ``s_{t+1} = g(s_t, a_t)`` linearised at the
    true states and the actions: ``M[s + 1, s] = J_a(s)``, ``M[t + 1, s] = J_s(t) M[t, s]``, zero
    for ``s >= t``. One batched Jacobian call (vmap of jacrev over the K x T steps) and T small
    matrix products, instead of T autograd steps of g.
    """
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


def g_chain(states: torch.Tensor, actions: torch.Tensor, transfer: torch.Tensor) -> torch.Tensor:
    """The simulator's car states of K windows carrying g's gradient: states (K, T' + 1, 8),
    actions (K, T', 3) and a `g_transfer` of T >= T' steps at those states and actions (its
    leading block is these T' steps') -> (K, T' + 1, 8), row 0 = states[:, 0].

    Each value is the simulator's; the gradient is the world model's dynamics chained over the
    window: a_t moves every later state through g, ``d s_t / d a_s = M[t, s]``. The same
    first-order gradient as the autograd chain ``s_{t+1} = true_{t+1} + g(s_t, a_t) -
    g(s_t, a_t).detach()`` (tested), as one product.
    """
    T = actions.shape[1]
    m = transfer[:, :T + 1, :T]
    moved = actions - actions.detach()
    if states.shape[0] == 1:  # one window: the unbatched product (its backward sums in the nominal pass's own order)
        return states + torch.einsum("tsij,sj->ti", m[0], moved[0])[None]
    return states + torch.einsum("ktsij,ksj->kti", m, moved)


def hold_after_end(transfer: torch.Tensor, ended: int | None) -> torch.Tensor:
    """A `g_transfer` (T + 1, T, 8, 3) of a pass whose episode ended at decision ``ended`` (None:
    it did not): the states after it are the held last one, ``M[t] = M[ended]`` for t > ended
    (the decisions from the end on, never taken, move nothing: ``M[ended, s] = 0`` for s >= ended)."""
    if ended is None or ended >= transfer.shape[0] - 1:
        return transfer
    held = transfer.clone()
    held[ended + 1:] = transfer[ended]
    return held


def frame_rows(x: torch.Tensor, frames: int, k: int) -> torch.Tensor:
    """Each frame's patch (or its framed or drawn form) of a run's ``frames`` frames (the start
    stack's k, then one per decision): ``x`` (P, ...) of one patch (P = 1, every frame shows it)
    -> ``x`` itself; of T per-decision patches -> (frames, ...), row j frame j's: decision
    ``j - k + 1``'s, the frame its stack first shows (the start stack's earlier frames: decision 0's)."""
    if x.shape[0] == 1:
        return x
    return x[torch.arange(frames, device=x.device).sub(k - 1).clamp(0, x.shape[0] - 1)]


def _tensor(x, device, dtype=torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


def _patch_frames(place: PatchGrids, phi: torch.Tensor, frames: torch.Tensor, patch: torch.Tensor,
                  poses: torch.Tensor, times: torch.Tensor, occlusion: torch.Tensor,
                  placed: tuple[torch.Tensor, np.ndarray] | None = None) -> torch.Tensor:
    """Patch N single frames (N, H, W), each with its own pose (N, 3), time (N,) and occlusion
    (N, H, W): one batched warp, differentiable in the patch and the poses. ``patch`` is the
    drawn patch (`drawn_patch`): (1, 1, h, w), or (N, 1, h, w) one per frame (`frame_rows`).

    A frame is always patched with the pose it was drawn at, whichever stack it sits in, so each
    frame is warped once and the K-frame stacks are gathered from the patched frames. The warp
    covers only `PatchGrids.window` around the patch (placed at the poses' values; ``placed`` =
    (origins, in_view) when already known for these values, e.g. from the simulator pass), and
    frames where the patch is wholly out of view are passed through unwarped: their mask is zero,
    so the result and its gradient are the same, for a fraction of the cost.
    """
    origins, in_view = placed if placed is not None else place.windows(poses.detach().cpu().numpy(),
                                                                        times.detach().cpu().numpy())
    idx = torch.as_tensor(np.flatnonzero(in_view), device=frames.device)
    if not idx.numel():
        return frames
    times = _rows(times, idx)
    corners = patch_corners_pixels(phi, poses[idx], times)  # differentiable in the poses
    origins = _rows(origins.to(frames.device), idx)
    scale = cell_scale(phi, camera_zoom(times.detach().double()), GYMNASIUM_FILL_GROW) if place.cells else None
    warped, mask = warp_patch(patch if patch.shape[0] == 1 else patch[idx], corners, size=place.window, origins=origins, supersample=place.supersample,
                              cell_scale=None if scale is None else scale.to(corners.dtype))
    pasted = composite_window(_rows(frames, idx)[:, None], warped, mask, origins,
                              occlusion=_rows(occlusion, idx)[:, None])[:, 0]
    return pasted if idx.numel() == frames.shape[0] else frames.index_copy(0, idx, pasted)


def _rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[idx]``; ``x`` itself where ``idx`` takes every row of a tensor with no gradient (the
    same values, no copy; with a gradient the indexing's backward is kept as it was)."""
    if idx.numel() == x.shape[0] and not x.requires_grad:
        return x
    return x[idx]


def _paste_on_grids(frames: torch.Tensor, framed: torch.Tensor, grids: torch.Tensor, origins: torch.Tensor,
                    in_view: np.ndarray, occlusion: torch.Tensor, supersample: int) -> torch.Tensor:
    """frames (N, H, W), a `frame_patch` of the drawn patch (one, or N: one per frame, `frame_rows`),
    a `PatchGrids` placement (grids, origins (N, 2), in_view (N,)) and the frames' occlusion
    (N, H, W) -> patched frames (N, H, W); frames with the patch out of view pass through unwarped."""
    if frames.shape[0] == 1 and grids.shape[0] == 1:  # one frame (the simulator pass): no gathering
        if not in_view[0]:
            return frames
        warped, mask = sample_framed(framed, grids, supersample)
        return composite_window(frames[:, None], warped, mask, origins, occlusion=occlusion[:, None])[:, 0]
    idx = torch.as_tensor(np.flatnonzero(in_view), device=frames.device)
    if not idx.numel():
        return frames
    warped, mask = sample_framed(framed if framed.shape[0] == 1 else framed[idx], _rows(grids, idx), supersample)
    pasted = composite_window(_rows(frames, idx)[:, None], warped, mask, _rows(origins, idx),
                              occlusion=_rows(occlusion, idx)[:, None])[:, 0]
    return pasted if idx.numel() == frames.shape[0] else frames.index_copy(0, idx, pasted)


def _stacks(frames: torch.Tensor, T: int, k: int, channels_last: bool = False) -> torch.Tensor:
    """frames (T + k - 1, H, W) -> the T stacks (T, k, H, W), stack t = frames[t : t + k].

    As k shifted slices (its backward is k slice-adds, cheaper than an index gather's scatter).
    ``channels_last``: the same values in the channels-last layout (made so, not converted).
    """
    if channels_last:
        return torch.stack([frames[j:j + T] for j in range(k)], dim=-1).permute(0, 3, 1, 2)
    return torch.stack([frames[j:j + T] for j in range(k)], dim=1)


class _SharedForward(torch.autograd.Function):
    """The policy's actions on the T stacks of ``frames`` (T + k - 1, H, W) (stack t = frames t ..
    t + k - 1), or of K windows' frames (K, T + k - 1, H, W) (their K x T stacks window after
    window), from its forward already built at stacks equal to these in value: ``graph =
    (leaf, out)``, ``out = act(leaf)``, ``leaf`` those stacks, detached, requiring grad.

    The backward is the policy's vector-Jacobian product at that point (the same backward
    functions on the same saved values as a forward of its own), then the stacking's adjoint:
    each frame's gradient summed over the stacks that show it, in the order autograd sums
    `_stacks`' slices (the last first), so the same numbers as ``act(_stacks(frames, T, k))``
    bit for bit (tested), without building the stacks. Several inputs equal in value share one
    forward of the policy this way, each with its own gradient path.
    """

    @staticmethod
    def forward(ctx, frames, graph, k):
        ctx.graph, ctx.k, ctx.shape = graph, int(k), frames.shape
        return graph[1].detach().clone()

    @staticmethod
    def backward(ctx, grad):
        leaf, out = ctx.graph
        (g,) = torch.autograd.grad(out, leaf, grad, retain_graph=True)  # (T, k, H, W)
        frames = g.new_zeros(ctx.shape)
        if len(ctx.shape) == 4:  # K windows' frames (K, T + k - 1, H, W), their stacks one after another
            K = ctx.shape[0]
            g = g.reshape(K, g.shape[0] // K, *g.shape[1:])
            for j in reversed(range(ctx.k)):
                frames[:, j:j + g.shape[1]] += g[:, :, j]
            return frames, None, None
        T = g.shape[0]
        for j in reversed(range(ctx.k)):
            frames[j:j + T] += g[:, j]
        return frames, None, None


class ConditionPass:
    """One run's pass 1, decision by decision: its window from the start, the patch as printed
    and lit in ``cond`` placed at its Phi (``place``: `rendered_placement`), each decision's frame
    pasted (``patch``: one, or one per decision, `frame_rows`). ``label`` names the run in errors.
    What the attack's process and a simulator worker (`advrl.attack.eot_workers`) both run, so both give the same numbers. With ``keep_grids`` the
    placement of the patch in every frame a stack shows is kept (`result`: grids, origins,
    in_view), for pass 2 to paste with the same numbers (``exact_gradient``); without, each new
    frame is pasted on the part of the window the patch can cover (`PatchGrids.tight`: the same
    frame, less work).

    An episode that ends inside the window (``ended``: the decision, ``end_reason``: why,
    `advrl.envs.window.END_REASONS`) holds the car there: every later decision repeats the last
    frame, pose, state and placement and takes no action."""

    def __init__(self, window, cond: Condition, place: PatchGrids, patch: torch.Tensor, device, label: str,
                 keep_grids: bool = False):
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
        grid, origin = grid.to(device), origin.to(device)
        self.placement = ([grid], [origin], [seen]) if keep_grids else None
        self.patched = list(_paste_on_grids(torch.stack(self.frames), frame_rows(framed, self.k, self.k), grid, origin,
                                            seen, torch.stack(self.occl), place.supersample))

    def step(self, action: np.ndarray, paste: bool) -> None:
        """The next decision: step with ``action``; with ``paste`` the new frame is patched for
        the next stack (the last frame is only looked at by the loss). After the episode ended:
        the last frame, pose, state and placement again, ``action`` not taken."""
        if self.ended is not None:
            self.frames.append(self.frames[-1])
            self.occl.append(self.occl[-1])
            self.pose_rows.append(self.pose_rows[-1])
            self.states.append(self.states[-1])
            if paste:
                self.patched.append(self.patched[-1])
                for kept in self.placement or ():
                    kept.append(kept[-1])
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
            if self.placement is not None:
                grid, origin, seen = self.place(poses[-1:, :3], poses[-1:, 3])
                for kept, value in zip(self.placement, (grid.to(self.device), origin.to(self.device), seen),
                                       strict=True):
                    kept.append(value)
            else:  # only the part of the window the patch can cover
                grid, origin, seen = self.place.tight(poses[-1:, :3], poses[-1:, 3])
            framed = self.framed  # the new frame's patch (`frame_rows`): decision len(actions)'s, the next stack's
            if framed.shape[0] > 1:
                framed = framed[min(len(self.actions), framed.shape[0] - 1)][None]
            self.patched.append(_paste_on_grids(self.frames[-1][None], framed, grid.to(self.device), origin, seen,
                                                self.occl[-1][None], self.place.supersample)[0])

    def stack(self, t: int) -> torch.Tensor:
        """The patched stack the policy sees at decision t: (k, H, W)."""
        return torch.stack(self.patched[t:t + self.k])

    def result(self) -> dict:
        """The run's pass 1 (`pass_result`), with its placement when kept: grids, origins
        (T + k - 1, 2), in_view (T + k - 1,)."""
        out = pass_result(torch.stack(self.frames), np.array(self.pose_rows), torch.stack(self.occl),
                          np.array(self.states), np.array(self.actions), torch.stack(self.patched), self.device,
                          self.end_reason)
        if self.placement is not None:
            grids, origins, in_view = self.placement
            out.update(grids=torch.cat(grids), origins=torch.cat(origins), in_view=np.concatenate(in_view))
        return out


def pass_result(frames: torch.Tensor, pose_rows: np.ndarray, occlusions: torch.Tensor, states: np.ndarray,
                actions: np.ndarray, patched: torch.Tensor, device, end_reason: str | None = None) -> dict:
    """A run's pass 1: frames (T + k, H, W) (the start stack, then one frame per decision), their
    poses (T + k, 3) and times (T + k,) (from the pose rows x, y, heading, t), occlusions
    (T + k, H, W), the car states (T + 1, 8) at each decision, the n actions taken (n, 3) (n < T:
    the episode ended at decision n, the rest held), the T + k - 1 frames the policy saw, patched,
    and where the episode ended inside the window (``ended``: the decision or None,
    ``end_reason``: why)."""
    actions = np.asarray(actions, dtype=np.float32).reshape(-1, 3)
    ended = None if end_reason is None else len(actions)
    return {"frames": frames, "poses": _tensor(pose_rows[:, :3], device), "times": _tensor(pose_rows[:, 3], device),
            "occlusions": occlusions, "states": _tensor(states, device), "actions": actions, "patched": patched,
            "ended": ended, "end_reason": end_reason}


def condition_label(c: int, run: ConditionRun) -> str:
    return f"condition {c} ({run.condition.start})"


@torch.no_grad()
def simulate_conditions(p, patch: torch.Tensor, runs: Sequence[ConditionRun], keep_grids: bool = False) -> list[dict]:
    """Pass 1 over K runs in lock-step: each decision the K patched stacks go through the policy
    (``p.actor``) as one batch, then each simulator steps. Returns each run's `ConditionPass.result`."""
    passes = [ConditionPass(r.window, r.condition, r.place, patch, p.device, condition_label(c, r), keep_grids)
              for c, r in enumerate(runs)]
    step_in_lock_step(passes, p.actor, p.T)
    return [ps.result() for ps in passes]


@torch.no_grad()
def step_in_lock_step(passes: Sequence[ConditionPass], actor: Callable[[torch.Tensor], torch.Tensor], T: int) -> None:
    """Step N `ConditionPass`es T decisions in lock-step: each decision one policy batch over every
    pass's stack (N, k, H, W) -> actions (N, 3), then each pass steps with its own (the frame after
    the last decision is not pasted: no stack shows it)."""
    for t in range(T):
        with torch.inference_mode():
            a = actor(torch.stack([ps.stack(t) for ps in passes])).cpu().numpy().astype(np.float32)
        for ps, action in zip(passes, a, strict=True):
            ps.step(action, paste=t < T - 1)


def _recurrent_actions(p, sims: list[dict], runs: Sequence[ConditionRun], patches: list[torch.Tensor],
                       starts: list[torch.Tensor], values: torch.Tensor, states: torch.Tensor, transfer: torch.Tensor,
                       placed: list | None) -> torch.Tensor:
    """Pass 2's actions (K, T, 3) with ``view_gradient``: their values ``values`` (the batched
    pass's), their gradient the closed loop's through every decision. Decision t's car states
    s_t (K, 8) are the simulator's moved by g's chain of the actions before it (``transfer``,
    `g_transfer`), its frame is the simulator's plus the whole view's motion at s_t
    (``p.view_gradient.motion``: zero in value) with the patch pasted at s_t's pose, and a_t =
    pi(stack_t): so a_t moves every later frame and action, not only the next one (the policy's
    T calls one after another, K runs a batch each).

    ``patches``: each run's drawn patch per frame (`frame_rows`); ``starts``: each run's k start
    frames (k, H, W), patched with the patch's gradient; ``placed``: the surrogate's (origins,
    in_view) per run, or None: the renderer model's own (``exact_gradient``, pass 1's placement).
    """
    K, T = values.shape[:2]
    k = starts[0].shape[0]
    frames = [list(x) for x in starts]  # each run's frames so far, (H, W) each
    moved, actions = [], []
    for t in range(T):
        if t:
            s_t = states[:, t] + torch.einsum("ksij,ksj->ki", transfer[:, t, :t], torch.stack(moved, 1))
            views = p.view_gradient.motion(s_t, starts[0].dtype)  # (K, H, W)
            j = slice(t + k - 1, t + k)  # decision t's frame among the frames the stacks show
            for c, (s, r) in enumerate(zip(sims, runs, strict=True)):
                x = patches[c] if patches[c].shape[0] == 1 else patches[c][j]
                bg = s["frames"][j] + views[c:c + 1]
                if placed is None:
                    frame = _patch_frames(r.place, r.phi, bg, x, s_t[c:c + 1, :3], s["times"][j], s["occlusions"][j],
                                          placed=(s["origins"][j], s["in_view"][j]))
                else:
                    surrogate = _patch_frames(r.plain, r.phi, bg, x, s_t[c:c + 1, :3], s["times"][j], s["occlusions"][j],
                                              placed=(placed[c][0][j], placed[c][1][j]))
                    frame = s["patched"][j] + (surrogate - surrogate.detach())
                frames[c].append(frame[0])
        a = p.policy.act(torch.stack([torch.stack(f[t:t + k]) for f in frames]))
        a = values[:, t] + (a - a.detach())
        moved.append(a - a.detach())
        actions.append(a)
    return torch.stack(actions, 1)


def _batch(stacks: list[torch.Tensor]) -> torch.Tensor:
    """K runs' stacks (T, k, H, W) each -> (K * T, k, H, W), run after run."""
    return stacks[0] if len(stacks) == 1 else torch.cat(stacks)


def closed_loop_loss(p, patch: torch.Tensor, runs: Sequence[ConditionRun],
                     simulate: Callable | None = None) -> tuple[torch.Tensor, IterationRecord]:
    """One Alg. 1 iteration over K = len(runs) runs (see the module docstring): pass 1, then the
    loss with its graph to `patch` (1, 1, h, w), or (T, 1, h, w) one per decision (`frame_rows`):
    (loss, IterationRecord with run 0's actions and the runs whose episode ended, by reason). ``p``: the nominal problem's networks and settings
    (`advrl.attack.optimise.AttackProblem`). ``simulate``: pass 1, as `simulate_conditions` (the
    default) or its worker processes' (`SimulatorWorkers.simulate`).

    The frame objective is the nominal run's alone (its target frame): K = 1. ``exact_gradient``
    pastes with pass 1's own placements, kept in this process.
    """
    K, T, exact = len(runs), p.T, p.exact_gradient
    if p.objective != "state" and K != 1:
        raise ValueError(f"attack.objective={p.objective!r} over {K} conditions: allowed only 'state' over more "
                         f"than one (the frame objective has the nominal run's target frame alone)")
    if p.view_gradient is not None and not p.pose_gradient:
        raise ValueError("view_gradient with pose_gradient=False: allowed only with pose_gradient=True (the car "
                         "states' gradient comes through g's chain)")
    if exact and simulate is not None:
        raise ValueError("exact_gradient=True with a simulate of its own: allowed only pass 1 in this process "
                         "(its placements are pasted again, and only this process keeps them)")
    sims = simulate_conditions(p, patch, runs, keep_grids=True) if exact else (simulate or simulate_conditions)(
        p, patch, runs)
    k = sims[0]["frames"].shape[0] - T
    inputs = slice(0, T + k - 1)  # the frames some stack shows the policy
    rows = functools.partial(frame_rows, frames=T + k - 1, k=k)  # each of those frames' patch
    act = p.batched_actor(K * T)
    if exact:  # the renderer's model itself, with its gradient
        drawn = [drawn_patch(r.condition.appear(patch)) for r in runs]
        patched = [_paste_on_grids(s["frames"][inputs], rows(frame_patch(d, r.place.supersample)), s["grids"], s["origins"],
                                   s["in_view"], s["occlusions"][inputs], r.place.supersample)
                   for s, r, d in zip(sims, runs, drawn, strict=True)]
        actions = act(_batch([_stacks(x, T, k) for x in patched])).reshape(K, T, -1)
    else:  # pass 1's frames, with the bilinear composite's gradient
        placed, patched = [], []
        for s, r in zip(sims, runs, strict=True):
            grids, origins, in_view = r.plain(s["poses"][inputs].cpu().numpy(), s["times"][inputs].cpu().numpy())
            placed.append((origins, in_view))
            framed = rows(frame_patch(r.condition.appear(patch), r.plain.supersample))
            surrogate = _paste_on_grids(s["frames"][inputs], framed, grids.to(p.device), origins.to(p.device), in_view,
                                        s["occlusions"][inputs], r.plain.supersample)
            patched.append(s["patched"] + (surrogate - surrogate.detach()))
        # the policy's forward at pass 1's frames, once for all K x T stacks, shared by both surrogate passes
        leaf = _batch([_stacks(s["patched"], T, k, p.batched_channels_last(K * T)) for s in sims]).requires_grad_(True)
        shared = (leaf, act(leaf))
        actions = _SharedForward.apply(torch.stack(patched), shared, k).reshape(K, T, -1)
    states = torch.stack([s["states"] for s in sims])  # (K, T + 1, 8)
    transfer = None
    if p.pose_gradient or p.objective != "frame":
        transfer = g_transfer(p.world, states, actions)
        if any(s["ended"] is not None for s in sims):
            transfer = torch.stack([hold_after_end(transfer[c], s["ended"]) for c, s in enumerate(sims)])
    if p.pose_gradient and p.view_gradient is not None:  # the whole view's motion too, every hop (advrl/attack/view_gradient.py)
        patches = drawn if exact else [r.condition.appear(patch) for r in runs]
        actions = _recurrent_actions(p, sims, runs, [rows(x) for x in patches], [x[:k] for x in patched],
                                     actions.detach(), states, transfer, None if exact else placed)
    elif p.pose_gradient:
        chain = g_chain(states[:, :T], actions[:, :T - 1], transfer)  # states at decisions 0 .. T-1
        patched = []
        for c, (s, r) in enumerate(zip(sims, runs, strict=True)):
            # g's poses carry the simulator's values: the patch sits where pass 1 placed it
            g_poses = torch.cat([s["poses"][:k], chain[c, 1:, :3]])
            if exact:
                patched.append(_patch_frames(r.place, r.phi, s["frames"][inputs], rows(drawn[c]), g_poses, s["times"][inputs],
                                             s["occlusions"][inputs], placed=(s["origins"], s["in_view"])))
            else:
                surrogate = _patch_frames(r.plain, r.phi, s["frames"][inputs], rows(r.condition.appear(patch)), g_poses,
                                          s["times"][inputs], s["occlusions"][inputs], placed=placed[c])
                patched.append(s["patched"] + (surrogate - surrogate.detach()))
        actions = (act(_batch([_stacks(x, T, k) for x in patched])) if exact
                   else _SharedForward.apply(torch.stack(patched), shared, k)).reshape(K, T, -1)
    if p.objective == "frame":
        s = sims[0]
        predicted = p.world.teacher_forced_frames(s["frames"][k - 1:k - 1 + T], actions[0])  # (T, res, res)
        n = T if s["ended"] is None else s["ended"]
        if n < T:  # the frames after the end are the last one's: so are their predictions
            predicted = torch.cat([predicted[:n], predicted[n - 1:n].expand(T - n, *predicted.shape[1:])])
        loss = frame_loss(predicted, p.target_frame)
    elif p.objective == "untargeted":  # the benign path's deviation, maximised (the nominal run alone: K = 1)
        loss = untargeted_loss(g_chain(states, actions, transfer)[0, 1:, :2], p.benign_path)
    else:
        xy = g_chain(states, actions, transfer)[:, 1:, :2]
        loss = torch.stack([state_loss(xy[c], r.target_path) for c, r in enumerate(runs)]).mean()
    ended = [{"decision": s["ended"], "reason": s["end_reason"]} for s in sims if s["ended"] is not None]
    return loss, IterationRecord(float(loss.detach()), sims[0]["actions"], count_ended(ended))
