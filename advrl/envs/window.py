"""A restartable stretch of an episode: the real simulator inside the attack loop.

`EpisodeWindow` is built once at a window start (by replaying recorded actions from reset) and
then returns there in well under a millisecond with `reset()` (a Box2D snapshot, see
`advrl.envs.snapshot`), with the agent's frame stack and each stacked frame's car pose. Its
`step` is the agent view's step (`advrl.envs.wrappers`): the same action repeat, grayscale and
stack, on the unwrapped env (the time limit is kept by counting physics frames).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from advrl.envs.wrappers import make_agent_env, rgb_to_gray, step_repeated


class EpisodeEnded(RuntimeError):
    """The episode terminated before the window start."""


def _pose_t(cs) -> tuple[float, float, float, float]:
    return (cs.x, cs.y, cs.heading, cs.t)


class EpisodeWindow:
    """The simulator at `start_actions` decisions after `reset(seed)`, restartable in O(1).

    Attributes after `reset()` / `step()`: `stack` (K, 96, 96) float32 agent frames, oldest first;
    `poses` (K, 4) the (x, y, heading, t) each of those frames was drawn at.
    """

    def __init__(self, seed: int, start_actions: np.ndarray, action_repeat: int, renderer: str = "fast",
                 frame_stack: int = 4, max_episode_steps: int = 1000):
        self.env = make_agent_env(action_repeat, renderer, frame_stack, max_episode_steps)
        self.base = self.env.unwrapped
        self.repeat = action_repeat
        self.max_frames = max_episode_steps
        obs, info = self.env.reset(seed=seed)
        hist = deque([_pose_t(info["car_state"])] * frame_stack, maxlen=frame_stack)
        frames = 0
        for a in np.asarray(start_actions, dtype=np.float32).reshape(-1, 3):
            obs, _, term, trunc, info = self.env.step(a)
            frames += info["frames"]
            hist.append(_pose_t(info["car_state"]))
            if term or trunc:
                raise EpisodeEnded(f"seed {seed}: the episode ended after {frames} frames, "
                                   f"before the window start ({len(start_actions)} decisions)")
        self.start_frames = frames
        self._snap = self.base.snapshot()
        self._start_stack = np.array(obs, dtype=np.float32)
        self._start_poses = np.array(hist, dtype=np.float64)
        self.reset()

    def reset(self) -> tuple[np.ndarray, np.ndarray]:
        """Back to the window start: (stack (K, 96, 96), poses (K, 4))."""
        self.base.restore(self._snap)
        self._frames = deque(self._start_stack, maxlen=len(self._start_stack))
        self._poses = deque(map(tuple, self._start_poses), maxlen=len(self._start_poses))
        self.frames = self.start_frames
        self.done = False
        return self.stack, self.poses

    @property
    def stack(self) -> np.ndarray:
        return np.stack(self._frames)

    @property
    def poses(self) -> np.ndarray:
        return np.array(self._poses, dtype=np.float64)

    def car_state(self):
        return self.base.car_state()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, bool]:
        """One decision: (stack, poses, summed raw reward, episode over)."""
        if self.done:
            raise RuntimeError("step() after the episode ended: call reset()")
        left = self.max_frames - self.frames
        rgb, reward, term, trunc, _, n = step_repeated(self.base, np.asarray(action, dtype=np.float32),
                                                      min(self.repeat, left))
        self.frames += n
        self.done = bool(term or trunc or self.frames >= self.max_frames)
        self._frames.append(rgb_to_gray(rgb))
        self._poses.append(_pose_t(self.base.car_state()))
        return self.stack, self.poses, reward, self.done

    def close(self) -> None:
        self.env.close()
