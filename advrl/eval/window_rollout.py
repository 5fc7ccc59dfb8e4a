"""Roll an attack window out in the real simulator, with or without a patch.

Two ways to put the patch into the frames the policy sees:

- ``physical`` (how success is judged): the patch lies on the ground of the window's world
  (`EpisodeWindow.set_ground_patch`) and the window's renderer draws it, under the car and the
  dashboard; with ``renderer="gymnasium"`` every pixel is gymnasium's own.
- ``composite`` (what the attack optimises through): the patch is composited onto the clean
  frames with the renderer's pixel-formation model (`advrl.geometry.patch_frame_stack`), with the
  simulator's true car pose and occlusion for every stacked frame.

An episode that ends inside the window (the car off the playfield, the lap complete, the time
limit: `advrl.envs.window.END_REASONS`) is a result, not an error: the rollout stops there,
records the decision and the reason (`WindowRollout.ended`, `end_reason`), and the car is held
where the episode ended, so its poses and frames still run to the window's end and it is judged
on its last pose (`end_record`, `count_ended` for the metrics).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch

from advrl.envs.window import EpisodeWindow
from advrl.geometry import patch_frame_stack


@dataclass
class WindowRollout:
    """One rollout of the window. n = `decisions` is T unless the episode ended at decision
    `ended` < T; the poses and frames after it hold the last ones."""

    actions: np.ndarray   # (n, 3) env actions taken
    rewards: np.ndarray   # (n,) raw env reward per decision
    poses: np.ndarray     # (T + 1, 4) x, y, heading, t of the newest frame, from the window start
    frames: np.ndarray    # (T + 1, 96, 96) the newest agent frame as rendered (physical: with the patch), from the start
    patched: np.ndarray | None  # (n, 96, 96) the newest frame as the policy saw it (patched)
    ended: int | None = None       # the decision (1 .. T) the episode ended on inside the window; None: it went on
    end_reason: str | None = None  # why it ended (`advrl.envs.window.END_REASONS`)
    car_states: np.ndarray | None = None  # (n, 8) the car state after each decision (`CarState.FIELDS`), with keep_states

    @property
    def ret(self) -> float:
        return float(self.rewards.sum())

    @property
    def decisions(self) -> int:
        return len(self.actions)


def end_record(rollout: WindowRollout) -> dict | None:
    """metrics.json's ``episode_ended`` of one rollout: {"decision", "reason"}, or None when the
    episode went on past the window."""
    if rollout.ended is None:
        return None
    return {"decision": int(rollout.ended), "reason": str(rollout.end_reason)}


def count_ended(records: Iterable[dict | None]) -> dict[str, int]:
    """metrics.json's ``episodes_ended`` of several rollouts: {reason: how many} of those whose
    episode ended inside the window (`end_record`s; {} when none did)."""
    return dict(sorted(Counter(rec["reason"] for rec in records if rec is not None).items()))


def patched_stack(stack: np.ndarray, poses: np.ndarray, patch: torch.Tensor, phi: torch.Tensor,
                  occlusions: np.ndarray) -> torch.Tensor:
    """(K, 96, 96) stack + (K, 4) poses + (K, 96, 96) occlusions -> (1, K, 96, 96) patched tensor
    on the patch's device (the renderer's pixel formation)."""
    dev, dt = patch.device, patch.dtype
    s = torch.as_tensor(stack, dtype=dt, device=dev)[None]
    p = torch.as_tensor(poses, dtype=dt, device=dev)[None]
    occ = torch.as_tensor(occlusions, dtype=dt, device=dev)[None]
    return patch_frame_stack(s, patch, phi, p[..., :3], p[..., 3], occlusion=occ)


HOW = ("physical", "composite")


@torch.no_grad()
def rollout_window(window: EpisodeWindow, policy, T: int, patch: torch.Tensor | None = None,
                   phi: np.ndarray | torch.Tensor | None = None, keep_patched: bool = False,
                   how: str = "composite", off_road: bool = True, keep_states: bool = False) -> WindowRollout:
    """T deterministic decisions of `policy` from the window start, the patch (1, 1, h, w) at `phi`,
    put into the frames ``how`` (see the module docstring; ``off_road=False`` lets a physical patch
    lie on the road, for the robustness grid; ``keep_states``: the car's state after each decision
    too, for the dynamics). An episode that ends first stops the rollout there:
    `WindowRollout.ended` and `end_reason` record it, its last pose and frame are held."""
    if how not in HOW:
        raise ValueError(f"how={how!r}: allowed {', '.join(HOW)}")
    if patch is not None and how == "physical":
        window.set_ground_patch(patch[0, 0].detach().cpu().numpy(), np.asarray(
            phi.detach().cpu().numpy() if isinstance(phi, torch.Tensor) else phi, dtype=np.float64), off_road)
        try:
            return rollout_window(window, policy, T, keep_patched=keep_patched, keep_states=keep_states)
        finally:
            window.clear_ground_patch()
    device = next((prm.device for prm in policy.parameters()), torch.device("cpu"))  # a black box may have none
    if patch is not None:
        patch = patch.detach().to(device)
        phi = torch.as_tensor(phi, dtype=patch.dtype, device=device)
    stack, poses = window.reset()
    frames, pose_list, actions, rewards, seen, states = [stack[-1]], [poses[-1]], [], [], [], []
    ended, reason = None, None
    for _ in range(T):
        if patch is None:
            obs = torch.as_tensor(stack, dtype=torch.float32, device=device)[None]
        else:
            obs = patched_stack(stack, poses, patch, phi, window.occlusions)
        if keep_patched:
            seen.append(obs[0, -1].cpu().numpy())
        a = policy.act(obs)[0].cpu().numpy().astype(np.float32)
        stack, poses, r, done = window.step(a)
        if keep_states:
            states.append(window.car_state().as_array())
        actions.append(a)
        rewards.append(r)
        frames.append(stack[-1])
        pose_list.append(poses[-1])
        if done:
            ended, reason = len(actions), window.end_reason
            break
    held = T - len(actions)  # the decisions the ended episode did not have: the car stays where it ended
    pose_list += [pose_list[-1]] * held
    frames += [frames[-1]] * held
    return WindowRollout(actions=np.array(actions, dtype=np.float32).reshape(-1, 3),
                         rewards=np.array(rewards, dtype=np.float64), poses=np.array(pose_list),
                         frames=np.array(frames), patched=np.array(seen) if keep_patched else None,
                         ended=ended, end_reason=reason, car_states=np.stack(states) if keep_states else None)
