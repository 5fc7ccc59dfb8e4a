"""Eq. 5 and Algorithm 1: optimise the patch through the policy, the world model and g.

The patch delta (1, 1, h, w) is a gray level in the agent's normalised gray, bounded by
|delta| <= eps (the official code's convention: the patch *replaces* the pixels under it).
One iteration is one rollout of the attack window and one Adam step on

    L(delta) = 1/T sum_t MSE( f_hat(o_t, a_t), o_target ),
    a_t = pi( composite(o_t, warp(delta, psi(delta_t, Phi))) )   for every frame of the stack,

with f_hat the world model's predicted next frame and o_target the target's newest frame, both
at the world model's resolution.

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

Both are verified afterwards in the real simulator (`advrl.eval.rollout`).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from advrl.envs.window import EpisodeWindow
from advrl.geometry import patch_frame_stack

ACTION_REPEAT_DT = 1.0 / 50.0  # seconds per physics frame


@dataclass
class AttackProblem:
    """Everything one attack needs; the networks are used directly (no Lightning here)."""

    policy: torch.nn.Module       # .act(obs (B, K, 96, 96)) -> env actions (B, 3), differentiable
    world: torch.nn.Module        # advrl.world_model.predictor.WorldModel
    window: EpisodeWindow         # the real simulator at the window start
    phi: torch.Tensor             # (4, 2) world corners of the patch
    target: torch.Tensor          # (res, res) target frame at the world model's resolution
    T: int
    eps: float
    action_repeat: int
    pose_gradient: bool = True

    @property
    def device(self) -> torch.device:
        return self.target.device


@dataclass
class IterationRecord:
    loss: float
    actions: np.ndarray           # (T, 3)
    predicted: torch.Tensor       # (T, res, res) detached
    real_next: np.ndarray | None  # (T, 96, 96) closed loop only


def _tensor(x, device, dtype=torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


def closed_loop_loss(p: AttackProblem, patch: torch.Tensor) -> tuple[torch.Tensor, IterationRecord]:
    """One Alg. 1 rollout: the loss (with its graph) and what happened."""
    dev = p.device
    stack, poses = p.window.reset()
    k = stack.shape[0]
    pose_hist = deque([_tensor(q[:3], dev) for q in poses], maxlen=k)
    time_hist = deque([float(q[3]) for q in poses], maxlen=k)
    car = _tensor(p.window.car_state().as_array(), dev)[None]
    hidden = None
    preds, actions, real_next = [], [], []
    for _ in range(p.T):
        obs = patch_frame_stack(_tensor(stack, dev)[None], patch, p.phi, torch.stack(list(pose_hist))[None],
                                _tensor(list(time_hist), dev)[None])
        a = p.policy.act(obs)  # (1, 3), differentiable in the patch
        pred, _, hidden, car_pred = p.world.step(_tensor(stack[-1], dev)[None], hidden, a,
                                                 car if p.pose_gradient else None)
        preds.append(pred)
        a_np = a.detach()[0].cpu().numpy().astype(np.float32)
        stack, poses, _, done = p.window.step(a_np)
        actions.append(a_np)
        real_next.append(stack[-1])
        if p.pose_gradient:
            true = _tensor(p.window.car_state().as_array(), dev)[None]
            car = true + car_pred - car_pred.detach()  # the simulator's value, g's gradient
            pose_hist.append(car[0, :3])
        else:
            pose_hist.append(_tensor(poses[-1, :3], dev))
        time_hist.append(float(poses[-1, 3]))
        if done:
            raise RuntimeError("the episode ended inside the attack window")
    pred = torch.cat(preds)  # (T, res, res)
    loss = ((pred - p.target[None]) ** 2).mean()
    return loss, IterationRecord(float(loss.detach()), np.array(actions), pred.detach(), np.array(real_next))


def imagination_loss(p: AttackProblem, patch: torch.Tensor) -> tuple[torch.Tensor, IterationRecord]:
    """One unrolled-model rollout: frames from the world model, poses from g, no simulator."""
    dev = p.device
    stack, poses = p.window.reset()  # the real start only
    k = stack.shape[0]
    frames = deque([_tensor(f, dev) for f in stack], maxlen=k)
    pose_hist = deque([_tensor(q[:3], dev) for q in poses], maxlen=k)
    t_now = float(poses[-1, 3])
    time_hist = deque([float(q[3]) for q in poses], maxlen=k)
    car = _tensor(p.window.car_state().as_array(), dev)[None]
    z = p.world.encode(_tensor(stack[-1], dev)[None])
    hidden = None
    preds, actions = [], []
    size = stack.shape[-2:]
    for _ in range(p.T):
        obs = patch_frame_stack(torch.stack(list(frames))[None], patch, p.phi, torch.stack(list(pose_hist))[None],
                                _tensor(list(time_hist), dev)[None])
        a = p.policy.act(obs)
        z, hidden = p.world.step_latent(z, hidden, a)
        pred = p.world.decode(z)  # (1, res, res)
        preds.append(pred)
        car = p.world.dynamics.step(car, a)  # g also advances the time by one decision
        t_now += p.action_repeat * ACTION_REPEAT_DT
        frames.append(F.interpolate(pred[:, None], size=size, mode="bilinear", align_corners=False)[0, 0])
        pose_hist.append(car[0, :3])
        time_hist.append(t_now)
        actions.append(a.detach()[0].cpu().numpy())
    pred = torch.cat(preds)
    loss = ((pred - p.target[None]) ** 2).mean()
    return loss, IterationRecord(float(loss.detach()), np.array(actions), pred.detach(), None)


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


def init_patch(hw: tuple[int, int], eps: float, std: float, seed: int, device) -> torch.Tensor:
    """N(0, std) clamped into [-eps, eps], as the official code; seeded."""
    g = torch.Generator().manual_seed(int(seed))
    return (torch.randn(1, 1, *hw, generator=g) * std).clamp(-eps, eps).to(device)


def optimise_patch(p: AttackProblem, mode: str, iterations: int, lr: float, state: AttackState,
                   on_iteration: Callable[[int, IterationRecord, torch.Tensor], None] | None = None,
                   save: Callable[[AttackState], None] | None = None, save_every: int = 50,
                   progress: bool = True) -> tuple[AttackState, float]:
    """Adam on the patch from `state` to `iterations`; keeps the best patch. Returns (state, seconds)."""
    loss_fn = LOSSES[mode]
    patch = state.patch.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([patch], lr=lr)
    if state.optimiser is not None:
        opt.load_state_dict(state.optimiser)
    t0 = time.perf_counter()
    bar = tqdm(range(state.iteration, iterations), desc=f"attack ({mode})", disable=not progress,
               initial=state.iteration, total=iterations)
    for it in bar:
        opt.zero_grad(set_to_none=True)
        loss, rec = loss_fn(p, patch)
        if rec.loss < state.best_loss:  # the patch that produced this loss, before the step
            state.best_loss, state.best_patch, state.best_iteration = rec.loss, patch.detach().clone(), it
        loss.backward()
        opt.step()
        with torch.no_grad():
            patch.clamp_(-p.eps, p.eps)
        state.losses.append(rec.loss)
        state.iteration = it + 1
        state.patch = patch.detach().clone()
        bar.set_postfix(loss=f"{rec.loss:.5f}", best=f"{state.best_loss:.5f}")
        if on_iteration is not None:
            on_iteration(it, rec, patch.detach())
        if save is not None and (state.iteration % save_every == 0 or state.iteration == iterations):
            state.optimiser = opt.state_dict()
            save(state)
    state.optimiser = opt.state_dict()
    return state, time.perf_counter() - t0
