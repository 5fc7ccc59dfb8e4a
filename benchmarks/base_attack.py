"""The attack's closed-loop iteration as it was before the speed work (commit 7fd1c9f3c6aa), kept
callable so that `benchmarks/bench_attack.py` measures the new iteration as a ratio to the old one
in the same run, and the tests check that the new one gives the same loss and gradient.

`closed_loop_loss(p, patch)` (and `imagination_loss`) take the same
`advrl.attack.optimise.AttackProblem` as the new one. Only the functions the speed work replaced are copied here (verbatim but for the policy's `act`,
which then also computed the unused value head); the rest is imported.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch
import torch.nn.functional as F
from torch.func import jacrev, vmap

from advrl.attack.closed_loop import SURROGATE_SUPERSAMPLE
from advrl.attack.optimise import AttackProblem
from advrl.attack.problem import IterationRecord
from advrl.envs.fast_renderer import ego_car_occlusion
from advrl.eval.objective import frame_loss, state_loss
from advrl.geometry.camera import camera_zoom
from advrl.geometry.gray import GRAY_HI, GRAY_LO
from advrl.geometry.patch import (
    GYMNASIUM_FILL_GROW,
    PatchGrids,
    cell_scale,
    composite,
    drawn_patch,
    frame_patch,
    patch_corners_pixels,
    sample_framed,
    warp_patch,
)
from advrl.policy.networks import BetaActorCritic, to_env_action


def _act(policy, obs: torch.Tensor) -> torch.Tensor:
    """The policy's act as it was: BetaActorCritic.act computed the value head too."""
    if type(policy) is BetaActorCritic:
        alpha, beta, _ = policy(obs)
        return to_env_action(alpha / (alpha + beta))
    return policy.act(obs)


def composite_window(frames: torch.Tensor, warped: torch.Tensor, mask: torch.Tensor, origins: torch.Tensor,
                     lo: float = GRAY_LO, hi: float = GRAY_HI, occlusion: torch.Tensor | None = None) -> torch.Tensor:
    """`composite` of a patch warped into windows (``warp_patch(..., origins=...)``).

    Args:
        frames: ``(B, C, H, W)`` frames.
        warped, mask: ``(B, C, h, w)`` and ``(B, 1, h, w)`` windows of the warped patch and mask.
        origins: ``(B, 2)`` integer ``(column, row)`` of each window's top-left pixel; the
            windows must lie inside the frames.
        occlusion: ``(B, 1, H, W)`` full-frame occlusion (see `composite`), or None.

    Returns:
        ``(B, C, H, W)``: equal to `composite` with the full-size warp whenever the mask is zero
        outside the windows (and the frames are in range). Differentiable in ``frames``,
        ``warped`` and ``mask``: the work (and the gradient's) is the windows', not the frames'.
    """
    b, c, height, width = frames.shape
    h, w = warped.shape[-2:]
    origins = origins.to(device=frames.device, dtype=torch.long)
    rows = origins[:, 1, None] + torch.arange(h, device=frames.device)  # (B, h)
    cols = origins[:, 0, None] + torch.arange(w, device=frames.device)  # (B, w)
    flat = (rows[:, :, None] * width + cols[:, None, :]).reshape(b, 1, h * w).expand(b, c, h * w)
    pixels = frames.reshape(b, c, height * width)
    region = pixels.gather(2, flat)
    occ = None
    if occlusion is not None:
        occ = occlusion.to(frames.dtype).reshape(occlusion.shape[0], 1, height * width)
        occ = occ.expand(b, 1, height * width).gather(2, flat[:, :1])
    new = composite(region, warped.reshape(b, -1, h * w), mask.reshape(b, 1, h * w), lo, hi, occ)
    return pixels.scatter(2, flat, new).reshape(b, c, height, width)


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
    times = times[idx]
    corners = patch_corners_pixels(phi, poses[idx], times)  # differentiable in the poses
    origins = origins.to(frames.device)[idx]
    scale = cell_scale(phi, camera_zoom(times.detach().double()), GYMNASIUM_FILL_GROW) if place.cells else None
    warped, mask = warp_patch(patch, corners, size=place.window, origins=origins, supersample=place.supersample,
                              cell_scale=None if scale is None else scale.to(corners.dtype))
    pasted = composite_window(frames[idx][:, None], warped, mask, origins, occlusion=occlusion[idx][:, None])[:, 0]
    return pasted if idx.numel() == frames.shape[0] else frames.index_copy(0, idx, pasted)


def _paste_on_grids(frames: torch.Tensor, framed: torch.Tensor, grids: torch.Tensor, origins: torch.Tensor,
                    in_view: np.ndarray, occlusion: torch.Tensor, supersample: int) -> torch.Tensor:
    """frames (N, H, W), a `frame_patch` of the drawn patch, a `PatchGrids` placement (grids, origins
    (N, 2), in_view (N,)) and the frames' occlusion (N, H, W) -> patched frames (N, H, W); frames
    with the patch out of view pass through unwarped."""
    idx = torch.as_tensor(np.flatnonzero(in_view), device=frames.device)
    if not idx.numel():
        return frames
    warped, mask = sample_framed(framed, grids[idx], supersample)
    pasted = composite_window(frames[idx][:, None], warped, mask, origins[idx], occlusion=occlusion[idx][:, None])[:, 0]
    return pasted if idx.numel() == frames.shape[0] else frames.index_copy(0, idx, pasted)


def _stacks(frames: torch.Tensor, T: int, k: int) -> torch.Tensor:
    """frames (T + k - 1, H, W) -> the T stacks (T, k, H, W), stack t = frames[t : t + k].

    As k shifted slices (its backward is k slice-adds, cheaper than an index gather's scatter).
    """
    return torch.stack([frames[j:j + T] for j in range(k)], dim=1)


@torch.no_grad()
def simulate_window(p: AttackProblem, patch: torch.Tensor) -> dict:
    """Pass 1 of Alg. 1: the real window under the patch, without gradients.

    Returns frames (T + K, 96, 96) (the start stack, then one frame per decision), their poses
    (T + K, 3), times (T + K,) and occlusions (T + K, 96, 96), the car states (T + 1, 8) at each
    decision, the actions (T, 3), the T + K - 1 frames the policy saw, patched (T + K - 1, 96, 96),
    and the placement of the patch in them (`PatchGrids`: grids, origins (T + K - 1, 2), in_view
    (T + K - 1,)), for pass 2 to paste with the same numbers.
    """
    dev = p.device
    place = p.patch_grids(tuple(patch.shape[-2:]))
    s = place.supersample
    framed = frame_patch(drawn_patch(patch), s)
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
    for t in range(p.T):
        a = _act(p.policy, torch.stack(patched[t:t + k])[None])[0].cpu().numpy().astype(np.float32)
        stack, poses, _, done = p.window.step(a)
        actions.append(a)
        frames.append(torch.from_numpy(np.asarray(stack[-1], dtype=np.float32)).to(dev))
        occl.append(torch.from_numpy(p.window.occlusion).to(dev))
        pose_rows.append(poses[-1])
        states.append(p.window.car_state().as_array())
        if done:
            raise RuntimeError("the episode ended inside the attack window")
        if t < p.T - 1:  # the last frame is only looked at by the loss
            grid, origin, seen = place(poses[-1:, :3], poses[-1:, 3])
            grids.append(grid.to(dev))
            origins.append(origin.to(dev))
            in_view.append(seen)
            patched.append(_paste_on_grids(frames[-1][None], framed, grids[-1], origins[-1], seen,
                                           occl[-1][None], s)[0])
    pose_rows = np.array(pose_rows)
    return {"frames": torch.stack(frames), "poses": _tensor(pose_rows[:, :3], dev),
            "times": _tensor(pose_rows[:, 3], dev), "occlusions": torch.stack(occl),
            "states": _tensor(np.array(states), dev),
            "actions": np.array(actions), "grids": torch.cat(grids), "origins": torch.cat(origins),
            "in_view": np.concatenate(in_view), "patched": torch.stack(patched)}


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
    sequential again.)
    """
    sim = simulate_window(p, patch)
    T, k = p.T, sim["frames"].shape[0] - p.T
    frames, poses, times = sim["frames"], sim["poses"], sim["times"]
    inputs = slice(0, T + k - 1)  # frames some stack shows the policy
    occl = sim["occlusions"][inputs]
    place = p.patch_grids(patch.shape[-2:])
    drawn = drawn_patch(patch)

    if p.exact_gradient:  # the renderer's model itself, with its gradient
        patched = _paste_on_grids(frames[inputs], frame_patch(drawn, place.supersample), sim["grids"],
                                  sim["origins"], sim["in_view"], occl, place.supersample)
    else:  # pass 1's frames, with the bilinear composite's gradient
        ss = SURROGATE_SUPERSAMPLE
        plain = p.patch_grids(patch.shape[-2:], supersample=ss)
        grids, origins, in_view = plain(poses[inputs].cpu().numpy(), times[inputs].cpu().numpy())
        surrogate = _paste_on_grids(frames[inputs], frame_patch(patch, ss), grids.to(p.device), origins.to(p.device),
                                    in_view, occl, ss)
        patched = sim["patched"] + (surrogate - surrogate.detach())
    actions = _act(p.policy, _stacks(patched, T, k))  # (T, 3)
    transfer = g_transfer(p.world, sim["states"], actions) if p.pose_gradient or p.objective == "state" else None
    if p.pose_gradient:
        chain = g_chain(p.world, sim["states"][:T], actions[:T - 1], transfer)  # states at decisions 0 .. T-1
        g_poses = torch.cat([poses[:k], chain[1:, :3]])
        # g_poses carry the simulator's values: the patch sits where pass 1 placed it
        if p.exact_gradient:
            patched = _patch_frames(place, p.phi, frames[inputs], drawn, g_poses, times[inputs], occl,
                                    placed=(sim["origins"], sim["in_view"]))
        else:
            surrogate = _patch_frames(plain, p.phi, frames[inputs], patch, g_poses, times[inputs], occl,
                                      placed=(origins, in_view))
            patched = sim["patched"] + (surrogate - surrogate.detach())
        actions = _act(p.policy, _stacks(patched, T, k))

    if p.objective == "frame":
        predicted = p.world.teacher_forced_frames(frames[k - 1:k - 1 + T], actions)  # (T, res, res)
        loss = frame_loss(predicted, p.target_frame)
    else:
        loss = state_loss(g_chain(p.world, sim["states"], actions, transfer)[1:, :2], p.target_path)
    return loss, IterationRecord(float(loss.detach()), sim["actions"])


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
        a = _act(p.policy, torch.stack(list(patched))[None])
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
