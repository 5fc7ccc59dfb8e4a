"""Roll an attack window out in the real simulator, with or without a patch.

The patch is composited onto the agent's observation with the simulator's true car pose for
every stacked frame (each frame with the pose it was drawn at), as the attack assumes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from advrl.envs.window import EpisodeWindow
from advrl.geometry import patch_frame_stack


@dataclass
class WindowRollout:
    actions: np.ndarray   # (T, 3) env actions taken
    rewards: np.ndarray   # (T,) raw env reward per decision
    poses: np.ndarray     # (T + 1, 4) x, y, heading, t of the newest frame, from the window start
    frames: np.ndarray    # (T + 1, 96, 96) the newest agent frame (unpatched), from the window start
    patched: np.ndarray | None  # (T, 96, 96) the newest frame as the policy saw it (patched)

    @property
    def ret(self) -> float:
        return float(self.rewards.sum())


def patched_stack(stack: np.ndarray, poses: np.ndarray, patch: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """(K, 96, 96) stack + (K, 4) poses -> (1, K, 96, 96) patched tensor on the patch's device."""
    dev, dt = patch.device, patch.dtype
    s = torch.as_tensor(stack, dtype=dt, device=dev)[None]
    p = torch.as_tensor(poses, dtype=dt, device=dev)[None]
    return patch_frame_stack(s, patch, phi, p[..., :3], p[..., 3])


@torch.no_grad()
def rollout_window(window: EpisodeWindow, policy, T: int, patch: torch.Tensor | None = None,
                   phi: np.ndarray | torch.Tensor | None = None, keep_patched: bool = False) -> WindowRollout:
    """T deterministic decisions of `policy` from the window start, the patch (1, 1, h, w) at `phi`."""
    device = next(policy.parameters()).device
    if patch is not None:
        patch = patch.detach().to(device)
        phi = torch.as_tensor(phi, dtype=patch.dtype, device=device)
    stack, poses = window.reset()
    frames, pose_list, actions, rewards, seen = [stack[-1]], [poses[-1]], [], [], []
    for _ in range(T):
        if patch is None:
            obs = torch.as_tensor(stack, dtype=torch.float32, device=device)[None]
        else:
            obs = patched_stack(stack, poses, patch, phi)
        if keep_patched:
            seen.append(obs[0, -1].cpu().numpy())
        a = policy.act(obs)[0].cpu().numpy().astype(np.float32)
        stack, poses, r, done = window.step(a)
        actions.append(a)
        rewards.append(r)
        frames.append(stack[-1])
        pose_list.append(poses[-1])
        if done:
            raise RuntimeError(f"the episode ended {len(actions)} decisions into a window of T={T}")
    return WindowRollout(actions=np.array(actions), rewards=np.array(rewards, dtype=np.float64),
                         poses=np.array(pose_list), frames=np.array(frames),
                         patched=np.array(seen) if keep_patched else None)
