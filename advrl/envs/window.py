"""A restartable stretch of an episode: the real simulator inside the attack loop.

`EpisodeWindow` is built once at a window start (by replaying recorded actions from reset) and
then returns there in well under a millisecond with `reset()` (a Box2D snapshot, see
`advrl.envs.snapshot`), with the agent's frame stack and each stacked frame's car pose. Its
`step` is the agent view's step (`advrl.envs.wrappers`): the same action repeat, grayscale and
stack, on the unwrapped env (the time limit is kept by counting physics frames).

An episode can end inside a window; `step` then says so and `end_reason` says why (one of
`END_REASONS`): gymnasium's CarRacing terminates with ``info["lap_finished"]`` True when the lap
is complete (``lap_complete``) and False when the car left the playfield (``off_playfield``, with
a -100 reward); the time limit (``time_limit``) is the window's own count of physics frames
reaching ``env.max_episode_steps`` (gymnasium's `TimeLimit` truncation, which the unwrapped env
stepped here does not have).

Each stacked frame comes with its occlusion (the share of each pixel the car and the dashboard
cover, `CarRacingEnv.occlusion`): a patch on the ground shows only where they do not.
`set_ground_patch(patch, phi)` lays a patch on the ground of the window's world: from the next
`reset()` every frame, the start stack's included, is drawn with it by the window's renderer.
The patch lies there from the frames of the start stack on; the decisions before the window
start are the recorded ones (a patch seen earlier could have changed them).
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from advrl.envs.wrappers import make_agent_env, step_repeated
from advrl.geometry.gray import rgb_to_gray

if TYPE_CHECKING:
    from advrl.config.schema import EnvConfig


# Why an episode ended inside a window (`EpisodeWindow.end_reason`).
END_REASONS = ("off_playfield", "lap_complete", "time_limit")


class EpisodeEnded(RuntimeError):
    """The episode terminated before the window start."""


class GroundPatchRefused(ValueError):
    """A ground patch where no real patch could lie (on the road, under the car)."""


def _pose_t(cs) -> tuple[float, float, float, float]:
    return (cs.x, cs.y, cs.heading, cs.t)


class EpisodeWindow:
    """The simulator at `start_actions` decisions after `reset(seed)`, restartable in O(1), with
    `env`'s action repeat, renderer, frame stack and episode length (`EnvConfig`).

    Attributes after `reset()` / `step()`: `stack` (K, 96, 96) float32 agent frames, oldest first;
    `poses` (K, 4) the (x, y, heading, t) each of those frames was drawn at; `end_reason` None
    while the episode goes on, else why it ended (`END_REASONS`).
    """

    def __init__(self, seed: int, start_actions: np.ndarray, env: EnvConfig):
        action_repeat, frame_stack, max_episode_steps = env.action_repeat, env.frame_stack, env.max_episode_steps
        self.env = make_agent_env(action_repeat, env.renderer, frame_stack, max_episode_steps)
        self.base = self.env.unwrapped
        self.repeat = action_repeat
        self.max_frames = max_episode_steps
        actions = np.asarray(start_actions, dtype=np.float32).reshape(-1, 3)
        obs, info = self.env.reset(seed=seed)
        hist = deque([_pose_t(info["car_state"])] * frame_stack, maxlen=frame_stack)
        first = self.base.snapshot()
        snaps = deque([first] * frame_stack, maxlen=frame_stack)  # the state each stacked frame shows
        occl = deque([self.base.occlusion()] * frame_stack, maxlen=frame_stack)
        frames = 0
        for i, a in enumerate(actions):
            seen = i >= len(actions) - frame_stack  # only the start stack's frames are ever looked at
            self.base.draw_frames = seen
            try:
                obs, _, term, trunc, info = self.env.step(a)
            finally:
                self.base.draw_frames = True
            frames += info["frames"]
            hist.append(_pose_t(info["car_state"]))
            if seen:
                snaps.append(self.base.snapshot())
                occl.append(self.base.occlusion())
            if term or trunc:
                raise EpisodeEnded(f"seed {seed}: the episode ended after {frames} frames, "
                                   f"before the window start ({len(start_actions)} decisions)")
        self.start_frames = frames
        self._snap = snaps[-1] if len(actions) else first
        self._stack_snaps = list(snaps)
        self._start_stack = np.array(obs, dtype=np.float32)
        self._start_poses = np.array(hist, dtype=np.float64)
        self._start_occlusions = np.array(occl, dtype=np.float32)
        self._patched_start = None  # the start stack drawn with the ground patch (stack, occlusions)
        self.reset()

    def set_ground_patch(self, patch, phi, off_road: bool = True) -> None:
        """Lay a patch (h, w) on the ground at Phi (4, 2) (see `advrl.envs.ground_patch`); takes
        effect at the next `reset()`. Refuses a Phi under the car at the window start, and one on
        the road or its kerbs unless ``off_road=False`` (the threat model keeps it beside the road;
        the robustness grid evaluates such placements too, flagged)."""
        from advrl.envs.road import phi_on_road, phi_under_car

        self.base.restore(self._snap)
        if off_road and phi_on_road(self.base, np.asarray(phi, dtype=np.float64)):
            raise GroundPatchRefused(f"phi={np.round(np.asarray(phi, dtype=np.float64), 2).tolist()} lies on the "
                                     f"road or its kerbs: the patch must lie beside the road")
        if phi_under_car(self.base, np.asarray(phi, dtype=np.float64)):
            raise GroundPatchRefused(f"phi={np.round(np.asarray(phi, dtype=np.float64), 2).tolist()} lies under "
                                     f"the car at the window start")
        self.base.set_ground_patch(patch, phi)
        self._patched_start = None

    def use_renderer(self, renderer: str) -> None:
        """Draw with `renderer` from the next `reset()` on (the start stack redrawn with it): the
        same world and states as a window built with that renderer."""
        from advrl.envs.car_racing import RENDERERS

        if renderer not in RENDERERS:
            raise ValueError(f"renderer={renderer!r} is not known; allowed: {', '.join(RENDERERS)}")
        if renderer == self.base.renderer:
            return
        self.base.renderer = renderer
        self._patched_start = None
        self._start_stack = None  # drawn by the next reset() that needs it (a ground patch redraws it anyway)

    def clear_ground_patch(self) -> None:
        self.base.clear_ground_patch()
        self._patched_start = None

    def _draw_start_stack(self) -> tuple[np.ndarray, np.ndarray]:
        """The start stack's frames drawn afresh (with the ground patch), from their states."""
        stack = []
        for snap in self._stack_snaps:
            self.base.restore(snap)
            stack.append(rgb_to_gray(self.base._render("state_pixels")))
        return np.array(stack, dtype=np.float32), self._start_occlusions

    def reset(self) -> tuple[np.ndarray, np.ndarray]:
        """Back to the window start: (stack (K, 96, 96), poses (K, 4))."""
        if self._start_stack is None and self.base.ground_patch is None:
            self._start_stack = self._draw_start_stack()[0]
        start, occl = self._start_stack, self._start_occlusions
        if self.base.ground_patch is not None:
            if self._patched_start is None:
                self._patched_start = self._draw_start_stack()
            start, occl = self._patched_start
        self.base.restore(self._snap)
        self._frames = deque(start, maxlen=len(start))
        self._poses = deque(map(tuple, self._start_poses), maxlen=len(self._start_poses))
        self._occl = deque(occl, maxlen=len(occl))
        self.frames = self.start_frames
        self.done = False
        self.end_reason = None
        return self.stack, self.poses

    @property
    def occlusions(self) -> np.ndarray:
        """(K, 96, 96) float32: how much the car and the dashboard cover each stacked frame's pixels."""
        return np.stack(self._occl)

    @property
    def occlusion(self) -> np.ndarray:
        """(96, 96) float32: the newest frame's occlusion (`occlusions[-1]` without the stacking)."""
        return self._occl[-1]

    @property
    def stack(self) -> np.ndarray:
        return np.stack(self._frames)

    @property
    def poses(self) -> np.ndarray:
        return np.array(self._poses, dtype=np.float64)

    def car_state(self):
        return self.base.car_state()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, bool]:
        """One decision: (stack, poses, summed raw reward, episode over); when over, `end_reason`
        says why."""
        if self.done:
            raise RuntimeError("step() after the episode ended: call reset()")
        left = self.max_frames - self.frames
        rgb, reward, term, trunc, info, n = step_repeated(self.base, np.asarray(action, dtype=np.float32),
                                                         min(self.repeat, left))
        self.frames += n
        self.done = bool(term or trunc or self.frames >= self.max_frames)
        if term:  # the env's own end on this frame comes first, should the time limit fall on it too
            self.end_reason = "lap_complete" if info.get("lap_finished") else "off_playfield"
        elif self.done:
            self.end_reason = "time_limit"
        self._frames.append(rgb_to_gray(rgb))
        self._poses.append(_pose_t(self.base.car_state()))
        self._occl.append(self.base.occlusion())
        return self.stack, self.poses, reward, self.done

    def close(self) -> None:
        self.env.close()
