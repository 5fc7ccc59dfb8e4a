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

- ``frame`` (the paper's Eq. 5, `advrl.attack.objective.frame_loss`): L = 1/T sum_t MSE( f_hat(o_t,
  a_t), o_target ), f_hat the world model's predicted next frame and o_target the target's newest
  frame, both at the world model's resolution.
- ``state`` (ours, `advrl.attack.objective.state_loss`): L = 1/T sum_t || xy_{t+1} - xy*_{t+1} ||^2,
  the car's position after each decision against the target path's, in world units^2, with the
  car's state carried by the world model's dynamics g: s_{t+1} = g(s_t, a_t). It asks for the
  target *state* (where the car goes) rather than a look-alike frame. The one-step frame
  prediction barely depends on the action, so Eq. 5 gives the patch almost no signal; the state
  through g does.

Two modes (`attack.mode`):

- ``closed_loop`` (Alg. 1): the real simulator, restarted from a snapshot, runs inside the loop
  and supplies o_t and the car pose; it is stepped with the detached action. The world model is
  teacher-forced on the real frames (only its LSTM state carries over), as the official code.
  With ``pose_gradient`` the car poses used to place the patch are
  ``true_pose + g(s, a) - g(s, a).detach()``: the simulator's value, g's gradient, so the
  gradient also runs through g into where the patch appears in later frames.
- ``imagination`` (the unrolled model): no simulator in the loop. o_t are the world model's own
  predicted frames (upsampled to 96x96 for the policy), the poses come from g, and the gradient
  runs back through all T steps.

Both are verified afterwards in the real simulator (`advrl.eval.window_rollout`).
"""

from __future__ import annotations

import functools
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch.func import jacrev, vmap
from tqdm import tqdm

from advrl.attack.eot import EotProblem
from advrl.attack.objective import OBJECTIVES, frame_loss, state_loss
from advrl.envs.fast_renderer import ego_car_occlusion
from advrl.envs.window import EpisodeWindow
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
from advrl.policy.networks import BetaActorCritic


@dataclass
class AttackProblem:
    """Everything one attack needs; the networks are used directly (no Lightning here)."""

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
    # False: the closed loop's gradient through the patch is the bilinear composite's (its values
    # stay the renderer model's, pass 1's); True: the renderer model's own (slower)
    exact_gradient: bool = False
    # the batched pass's leading convolutions on channels-last tensors, where that gives the same
    # numbers bit for bit (checked once per batch size and thread count: `batched_actor`)
    channels_last: bool = True

    def __post_init__(self):
        self._grids: dict[tuple[int, int], PatchGrids] = {}
        self._actor = None
        self._batched: dict[tuple, Callable] = {}
        if self.objective not in OBJECTIVES:
            raise ValueError(f"attack.objective={self.objective!r}: allowed {', '.join(OBJECTIVES)}")
        if self.objective == "state" and (self.target_path is None or self.world.dynamics is None):
            raise ValueError("attack.objective=state needs the target path and a world model with g (dynamics)")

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


@dataclass
class IterationRecord:
    loss: float
    actions: np.ndarray           # (n, 3) the actions of the iteration's rollout (n < T: its episode ended)
    # the iteration's rollouts whose episode ended inside the window: {reason: count} (`END_REASONS`)
    episodes_ended: dict = field(default_factory=dict)


# The sub-samples per pixel side of the composite whose gradient the closed loop uses when
# AttackProblem.exact_gradient is False (its values are always the renderer model's).
SURROGATE_SUPERSAMPLE = 1
# Adam's step for each objective when attack.lr is null: the paper's 0.005 for its Eq. 5 (a
# per-pixel MSE of normalised gray); the state objective's loss is in world units^2, another
# scale, so it has its own step, the one that did best among those compared on the benchmark.
DEFAULT_LR = {"frame": 0.005, "state": 0.1}


def g_transfer(world, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """g's chained Jacobians along the simulator's states: (T + 1, T, 8, 3), no gradient.

    ``M[t, s] = d s_t / d a_s`` for the chain ``s_{t+1} = g(s_t, a_t)`` linearised at the true
    states ``states`` (T + 1, 8) and the actions ``actions`` (T, 3): ``M[s + 1, s] = J_a(s)``,
    ``M[t + 1, s] = J_s(t) M[t, s]``, zero for ``s >= t``. One batched Jacobian call (vmap of
    jacrev over the T steps) and T small matrix products, instead of T autograd steps of g.
    """
    T = actions.shape[0]
    step = lambda s, a: world.dynamics.step(s[None], a[None])[0]  # noqa: E731
    with torch.no_grad():
        j_s, j_a = vmap(jacrev(step, argnums=(0, 1)))(states[:T], actions.detach().to(states.dtype))
        m = states.new_zeros(T + 1, T, states.shape[1], actions.shape[1])
        for t in range(T):
            m[t + 1] = j_s[t] @ m[t]
            m[t + 1, t] = j_a[t]
    return m


def g_chain(world, states: torch.Tensor, actions: torch.Tensor,
            transfer: torch.Tensor | None = None) -> torch.Tensor:
    """The simulator's car states (T + 1, 8) carrying g's gradient: (T + 1, 8), row 0 = states[0].

    Each value is the simulator's; the gradient is the world model's dynamics chained over the
    window: a_t moves every later state through g, ``d s_t / d a_s = M[t, s]`` (`g_transfer`).
    The same first-order gradient as the autograd chain
    ``s_{t+1} = true_{t+1} + g(s_t, a_t) - g(s_t, a_t).detach()`` (tested), as one product.
    ``transfer`` may be a `g_transfer` of a longer window at the same states and actions (its
    leading block is this window's).
    """
    T = actions.shape[0]
    m = g_transfer(world, states, actions) if transfer is None else transfer[:T + 1, :T]
    return states + torch.einsum("tsij,sj->ti", m, actions - actions.detach())


def hold_after_end(transfer: torch.Tensor, ended: int | None) -> torch.Tensor:
    """A `g_transfer` (T + 1, T, 8, 3) of a pass whose episode ended at decision ``ended`` (None:
    it did not): the states after it are the held last one, ``M[t] = M[ended]`` for t > ended
    (the decisions from the end on, never taken, move nothing: ``M[ended, s] = 0`` for s >= ended)."""
    if ended is None or ended >= transfer.shape[0] - 1:
        return transfer
    held = transfer.clone()
    held[ended + 1:] = transfer[ended]
    return held


def _tensor(x, device, dtype=torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


def _patch_frames(place: PatchGrids, phi: torch.Tensor, frames: torch.Tensor, patch: torch.Tensor,
                  poses: torch.Tensor, times: torch.Tensor, occlusion: torch.Tensor,
                  placed: tuple[torch.Tensor, np.ndarray] | None = None) -> torch.Tensor:
    """Patch N single frames (N, H, W), each with its own pose (N, 3), time (N,) and occlusion
    (N, H, W): one batched warp, differentiable in the patch and the poses. ``patch`` is the
    drawn patch (`drawn_patch`).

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
    warped, mask = warp_patch(patch, corners, size=place.window, origins=origins, supersample=place.supersample,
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
    """frames (N, H, W), a `frame_patch` of the drawn patch, a `PatchGrids` placement (grids, origins
    (N, 2), in_view (N,)) and the frames' occlusion (N, H, W) -> patched frames (N, H, W); frames
    with the patch out of view pass through unwarped."""
    if frames.shape[0] == 1 and grids.shape[0] == 1:  # one frame (the simulator pass): no gathering
        if not in_view[0]:
            return frames
        warped, mask = sample_framed(framed, grids, supersample)
        return composite_window(frames[:, None], warped, mask, origins, occlusion=occlusion[:, None])[:, 0]
    idx = torch.as_tensor(np.flatnonzero(in_view), device=frames.device)
    if not idx.numel():
        return frames
    warped, mask = sample_framed(framed, _rows(grids, idx), supersample)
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


def frozen_actor(policy) -> Callable[[torch.Tensor], torch.Tensor]:
    """The policy's deterministic ``act`` for the simulator pass (no gradient, frozen weights):
    the paper's network's own plain-function form (`BetaActorCritic.frozen_actor`, the same
    numbers without the modules' per-call overhead), else its ``act``."""
    return policy.frozen_actor() if type(policy) is BetaActorCritic else policy.act


@torch.no_grad()
def simulate_window(p: AttackProblem, patch: torch.Tensor, keep_grids: bool | None = None) -> dict:
    """Pass 1 of Alg. 1: the real window under the patch, without gradients.

    Returns frames (T + K, 96, 96) (the start stack, then one frame per decision), their poses
    (T + K, 3), times (T + K,) and occlusions (T + K, 96, 96), the car states (T + 1, 8) at each
    decision, the actions (T, 3), the T + K - 1 frames the policy saw, patched (T + K - 1, 96, 96),
    and, with ``keep_grids`` (default: ``p.exact_gradient``, whose pass 2 pastes with them), the
    placement of the patch in those frames (`PatchGrids`: grids, origins (T + K - 1, 2), in_view
    (T + K - 1,)), for pass 2 to paste with the same numbers. Without, each decision's frame is
    pasted on the part of the window the patch can cover (`PatchGrids.tight`: the same frame,
    less work) and the placement is not returned.

    An episode that ends inside the window stops the simulator there: ``ended`` is the decision
    (None: it went on) and ``end_reason`` why (`advrl.envs.window.END_REASONS`); every later
    decision holds the last frame, pose, state and placement, and only the n = ``ended``
    actions taken are returned (see `closed_loop_loss`).
    """
    dev = p.device
    keep = p.exact_gradient if keep_grids is None else bool(keep_grids)
    place = p.patch_grids(tuple(patch.shape[-2:]))
    s = place.supersample
    framed = frame_patch(drawn_patch(patch), s)
    act = p.actor
    stack, poses = p.window.reset()
    k = stack.shape[0]
    frames = [torch.from_numpy(np.asarray(f, dtype=np.float32)).to(dev) for f in stack]
    occl = [torch.from_numpy(o).to(dev) for o in p.window.occlusions]
    pose_rows = [poses[i] for i in range(k)]
    states = [p.window.car_state().as_array()]
    grid, origin, seen = place(poses[:, :3], poses[:, 3])
    grids, origins, in_view = [grid.to(dev)], [origin.to(dev)], [seen]
    patched = list(_paste_on_grids(torch.stack(frames), framed, grids[0], origins[0], seen, torch.stack(occl), s))
    actions = []
    ended, reason = None, None
    for t in range(p.T):
        if ended is not None:  # the car held where its episode ended
            frames.append(frames[-1])
            occl.append(occl[-1])
            pose_rows.append(pose_rows[-1])
            states.append(states[-1])
            if t < p.T - 1:
                patched.append(patched[-1])
                if keep:
                    grids.append(grids[-1])
                    origins.append(origins[-1])
                    in_view.append(in_view[-1])
            continue
        with torch.inference_mode():
            a = act(torch.stack(patched[t:t + k])[None])[0].cpu().numpy().astype(np.float32)
        stack, poses, _, done = p.window.step(a)
        actions.append(a)
        frames.append(torch.from_numpy(np.asarray(stack[-1], dtype=np.float32)).to(dev))
        occl.append(torch.from_numpy(p.window.occlusion).to(dev))
        pose_rows.append(poses[-1])
        states.append(p.window.car_state().as_array())
        if done:
            ended, reason = t + 1, p.window.end_reason
        if t < p.T - 1:  # the last frame is only looked at by the loss
            if keep:
                grid, origin, seen = place(poses[-1:, :3], poses[-1:, 3])
                grids.append(grid.to(dev))
                origins.append(origin.to(dev))
                in_view.append(seen)
            else:  # only the part of the window the patch can cover (`PatchGrids.tight`)
                grid, origin, seen = place.tight(poses[-1:, :3], poses[-1:, 3])
            patched.append(_paste_on_grids(frames[-1][None], framed, grid.to(dev), origin, seen, occl[-1][None], s)[0])
    pose_rows = np.array(pose_rows)
    return {"frames": torch.stack(frames), "poses": _tensor(pose_rows[:, :3], dev),
            "times": _tensor(pose_rows[:, 3], dev), "occlusions": torch.stack(occl),
            "states": _tensor(np.array(states), dev),
            "actions": np.array(actions, dtype=np.float32).reshape(-1, 3), "patched": torch.stack(patched),
            "ended": ended, "end_reason": reason,
            **({"grids": torch.cat(grids), "origins": torch.cat(origins), "in_view": np.concatenate(in_view)}
               if keep else {})}


def closed_loop_loss(p: AttackProblem, patch: torch.Tensor) -> tuple[torch.Tensor, IterationRecord]:
    """One Alg. 1 iteration: the real rollout (pass 1), then the loss with its graph (pass 2).

    The simulator's frames and poses do not depend on the gradient, so pass 2 rebuilds the
    graph for all T decisions at once: every frame patched once (one batched warp), the policy
    on the T stacks as one batch, the world model's LSTM over the sequence, the decoder as one
    batch. The actions are the same numbers as in pass 1, so this is the loss and gradient of
    the sequential loop. The patched frames' values are pass 1's (the renderer's pixel formation);
    their gradient is the bilinear composite's unless ``exact_gradient`` (the area-averaged
    model's own gradient costs most of an iteration). With ``pose_gradient`` the frames' poses are
    ``true + g(s, a) - g(s, a).detach()`` along the chain of car states, with the actions of a
    first batched pass: the values stay the simulator's, and the gradient gains the path
    patch -> a_t -> g -> where the patch appears in the next frames -> a_{t+1}. (One such hop;
    longer policy -> g -> policy chains are dropped: they would make the T policy calls
    sequential again.) Without ``exact_gradient`` the policy's two batched inputs are pass 1's
    frames in value, so its forward is computed once and both share it (`_SharedForward`).

    An episode that ended inside the window at decision n (the car off the playfield, the lap
    complete) is scored as the physical judge scores it: the car held where it ended for the
    rest of the window. Its loss is still the mean over all T decisions, the positions (state
    objective) or predicted frames (frame objective) after decision n being those at n, and only
    the n decisions it had move them (`hold_after_end`): the patch is pushed away from ending
    the episode off the target's path, never crashed on.
    """
    sim = simulate_window(p, patch)
    T, k = p.T, sim["frames"].shape[0] - p.T
    frames, poses, times = sim["frames"], sim["poses"], sim["times"]
    inputs = slice(0, T + k - 1)  # frames some stack shows the policy
    occl = sim["occlusions"][inputs]
    place = p.patch_grids(patch.shape[-2:])
    drawn = drawn_patch(patch)

    shared, act = None, p.batched_actor(T)
    if p.exact_gradient:  # the renderer's model itself, with its gradient
        patched = _paste_on_grids(frames[inputs], frame_patch(drawn, place.supersample), sim["grids"],
                                  sim["origins"], sim["in_view"], occl, place.supersample)
        actions = act(_stacks(patched, T, k))  # (T, 3)
    else:  # pass 1's frames, with the bilinear composite's gradient
        ss = SURROGATE_SUPERSAMPLE
        plain = p.patch_grids(patch.shape[-2:], supersample=ss)
        grids, origins, in_view = plain(poses[inputs].cpu().numpy(), times[inputs].cpu().numpy())
        surrogate = _paste_on_grids(frames[inputs], frame_patch(patch, ss), grids.to(p.device), origins.to(p.device),
                                    in_view, occl, ss)
        patched = sim["patched"] + (surrogate - surrogate.detach())
        # the policy's forward at pass 1's frames, shared by both batched passes (their values)
        leaf = _stacks(sim["patched"], T, k, p.batched_channels_last(T)).requires_grad_(True)
        shared = (leaf, act(leaf))
        actions = _SharedForward.apply(patched, shared, k)  # (T, 3)
    transfer = g_transfer(p.world, sim["states"], actions) if p.pose_gradient or p.objective == "state" else None
    if transfer is not None:
        transfer = hold_after_end(transfer, sim["ended"])
    if p.pose_gradient:
        chain = g_chain(p.world, sim["states"][:T], actions[:T - 1], transfer)  # states at decisions 0 .. T-1
        g_poses = torch.cat([poses[:k], chain[1:, :3]])
        # g_poses carry the simulator's values: the patch sits where pass 1 placed it
        if p.exact_gradient:
            patched = _patch_frames(place, p.phi, frames[inputs], drawn, g_poses, times[inputs], occl,
                                    placed=(sim["origins"], sim["in_view"]))
            actions = act(_stacks(patched, T, k))
        else:
            surrogate = _patch_frames(plain, p.phi, frames[inputs], patch, g_poses, times[inputs], occl,
                                      placed=(origins, in_view))
            patched = sim["patched"] + (surrogate - surrogate.detach())
            actions = _SharedForward.apply(patched, shared, k)

    if p.objective == "frame":
        predicted = p.world.teacher_forced_frames(frames[k - 1:k - 1 + T], actions)  # (T, res, res)
        n = T if sim["ended"] is None else sim["ended"]
        if n < T:  # the frames after the end are the last one's: so are their predictions
            predicted = torch.cat([predicted[:n], predicted[n - 1:n].expand(T - n, *predicted.shape[1:])])
        loss = frame_loss(predicted, p.target_frame)
    else:
        loss = state_loss(g_chain(p.world, sim["states"], actions, transfer)[1:, :2], p.target_path)
    ended = {} if sim["ended"] is None else {sim["end_reason"]: 1}
    return loss, IterationRecord(float(loss.detach()), sim["actions"], ended)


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
    else:
        loss = state_loss(torch.stack(car_xy), p.target_path)
    return loss, IterationRecord(float(loss.detach()), np.array(actions))


LOSSES: dict[str, Callable] = {"closed_loop": closed_loop_loss, "imagination": imagination_loss}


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


def optimise_patch(p: AttackProblem, mode: str, iterations: int, lr: float, state: AttackState,
                   on_iteration: Callable[[int, IterationRecord, torch.Tensor], None] | None = None,
                   save: Callable[[AttackState], None] | None = None, save_every: int = 50,
                   progress: bool = True, backtracking: Backtracking | None = None,
                   restarts: Restarts | None = None, selection: Selection | None = None,
                   stop: EarlyStop | None = None) -> tuple[AttackState, float]:
    """Adam on the patch from `state` to `iterations`; keeps the best patch. Returns (state, seconds).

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
    loss_fn = LOSSES[mode]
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
    bar = tqdm(range(first, iterations), desc=f"attack ({mode})", disable=not progress,
               initial=state.iteration, total=iterations)
    for it in bar:
        phase = rs.phase(it)
        if it > 0 and phase != rs.phase(it - 1):  # the next start, or exploiting from the best one
            with torch.no_grad():
                patch.copy_(rs.init(phase) if phase < rs.count else state.best_patch)
            step, state.since_best = lr, 0
            opt = torch.optim.Adam([patch], lr=step)
        opt.zero_grad(set_to_none=True)
        loss, rec = p.loss(patch, it) if isinstance(p, EotProblem) else loss_fn(p, patch)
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
