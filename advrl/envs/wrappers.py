"""The agent's view of CarRacing: action repeat, paper-normalised grayscale, a 4-frame stack.

Stack, innermost first (built by `make_agent_env`):

    CarRacingEnv (gymnasium physics, fast or gymnasium renderer)
      -> TimeLimit(1000 raw frames), from gym.make, as CarRacing-v3
      -> RecordEpisodeStatistics        raw env return and length in raw frames
      -> ActionRepeat(k)                one decision = k physics frames, only the last one drawn
      -> TransformObservation(gray)     g = rgb . [0.299, 0.587, 0.114] / 128 - 1, float32 (96, 96)
      -> FrameStackObservation(4)       the last 4 agent frames, one per decision: (4, 96, 96)

Because the stack sits above the action repeat, its 4 frames are 4 distinct decisions apart
(k physics frames each), never 4 copies of one frame (a bug of the official evaluation code).
At reset the stack is padded with the reset frame, as the paper's PPO was trained.

T in the attack counts decisions: T decisions are T * k / 50 simulated seconds.
"""

from __future__ import annotations

from contextlib import contextmanager

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import FrameStackObservation, RecordEpisodeStatistics, TransformObservation

from advrl.envs import ENV_ID
from advrl.geometry.gray import GRAY_HI, GRAY_LO, rgb_to_gray

FRAME_STACK = 4


class ActionRepeat(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Repeat each action for `repeat` physics frames, drawing only the last one.

    Rewards are summed; the episode stops at the first terminated/truncated frame. Each step's
    info carries ``car_state`` (the `CarState` after the decision) and ``frames`` (physics frames
    actually simulated, < repeat only at the end of an episode).
    """

    def __init__(self, env: gym.Env, repeat: int):
        if isinstance(repeat, bool) or not isinstance(repeat, (int, np.integer)) or repeat < 1:
            raise ValueError(f"action_repeat={repeat!r} must be an int >= 1")
        gym.utils.RecordConstructorArgs.__init__(self, repeat=int(repeat))  # gym.make(env.spec) rebuilds it
        gym.Wrapper.__init__(self, env)
        self.repeat = int(repeat)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        info["car_state"] = self.env.unwrapped.car_state()
        return obs, info

    def step(self, action):
        obs, total, terminated, truncated, info, frames = step_repeated(self.env, action, self.repeat)
        info["car_state"] = self.env.unwrapped.car_state()
        info["frames"] = frames
        return obs, total, terminated, truncated, info


def step_repeated(env: gym.Env, action, repeat: int):
    """Step `env` (any wrapper of a CarRacingEnv, or the env itself) `repeat` times with `action`.

    Only the last frame is drawn. Returns (obs, summed reward, terminated, truncated, info of the
    last frame, frames simulated); stops at the first terminated/truncated frame, drawing it.
    """
    base = env.unwrapped
    total = 0.0
    for i in range(repeat):
        if i < repeat - 1:
            base.skip_next_render()
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        if terminated or truncated:
            if i < repeat - 1:  # the episode ended on a frame that was not drawn: draw it now
                obs = base._render("state_pixels")
            break
    return obs, total, terminated, truncated, info, i + 1


def gray_observation(env: gym.Env, to_gray=rgb_to_gray) -> gym.Env:
    """RGB (96, 96, 3) uint8 -> normalised gray (96, 96) float32 (`to_gray` does the conversion)."""
    h, w = env.observation_space.shape[:2]
    space = gym.spaces.Box(GRAY_LO, GRAY_HI, shape=(h, w), dtype=np.float32)
    return TransformObservation(env, to_gray, space)


def make_agent_env(
    action_repeat: int,
    renderer: str = "fast",
    frame_stack: int = FRAME_STACK,
    max_episode_steps: int = 1000,
    render_mode: str | None = None,
    to_gray=rgb_to_gray,
) -> gym.Env:
    """The agent's env: observations (frame_stack, 96, 96) float32, env actions (steer, gas, brake).

    `to_gray` replaces the grayscale conversion (e.g. the official code's float64 rgb2gray, which
    differs by float rounding only).
    """
    if isinstance(frame_stack, bool) or not isinstance(frame_stack, int) or frame_stack < 1:
        raise ValueError(f"frame_stack={frame_stack!r} must be an int >= 1")
    env = gym.make(ENV_ID, renderer=renderer, max_episode_steps=max_episode_steps, render_mode=render_mode)
    env = RecordEpisodeStatistics(env)
    env = ActionRepeat(env, action_repeat)
    env = gray_observation(env, to_gray)
    env = FrameStackObservation(env, frame_stack, padding_type="reset")
    return env


def car_state(env: gym.Env):
    """The `CarState` of the CarRacingEnv under any wrapper stack."""
    return env.unwrapped.car_state()


class GroundPatch(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Lay a gray patch on the ground of any gymnasium CarRacing env: its renderer draws it under
    the car and the dashboard from the first frame on (see `advrl.envs.ground_patch`).

    ``patch`` (h, w) normalised gray (``luma / 128 - 1``), ``phi`` (4, 2) world corners (patch
    top-left, top-right, bottom-right, bottom-left). On advrl's env (``advrl/CarRacing-v0``) both
    renderers draw it; on gymnasium's own ``CarRacing-v3`` its renderer does. Nothing else of the
    env changes: wrap an agent's env with it to evaluate that agent on a track with a patch on it.

    The patch lies on the ground while a call goes through the wrapper (`reset`, `step`, `render`,
    whatever the wrappers below it do in them); the env it wraps is left as it was, so stepped on
    its own, after `close` or once unwrapped it draws no patch. Its spec records the patch and Phi
    as lists: ``gym.make(env.spec)`` rebuilds it and ``env.spec.to_json()`` works.
    """

    def __init__(self, env: gym.Env, patch, phi):
        from gymnasium.envs.box2d.car_racing import CarRacing

        from advrl.envs.ground_patch import PlacedPatch

        if not isinstance(env.unwrapped, CarRacing):
            raise TypeError(f"GroundPatch wraps a CarRacing env; got {type(env.unwrapped).__name__}")
        placed = PlacedPatch(patch, phi)
        gym.utils.RecordConstructorArgs.__init__(self, patch=placed.values.tolist(), phi=placed.phi.tolist())
        gym.Wrapper.__init__(self, env)
        self.ground_patch = placed

    def reset(self, **kwargs):
        with self._on_the_ground():
            return self.env.reset(**kwargs)

    def step(self, action):
        with self._on_the_ground():
            return self.env.step(action)

    def render(self):
        with self._on_the_ground():
            return self.env.render()

    @contextmanager
    def _on_the_ground(self):
        """For the duration of one call: the patch on the ground of the env this wraps."""
        base = self.env.unwrapped
        if hasattr(base, "set_ground_patch"):  # advrl's env: both renderers draw its `ground_patch`
            before = base.ground_patch
            base.ground_patch = self.ground_patch
            try:
                yield
            finally:
                base.ground_patch = before
            return
        # gymnasium's own CarRacing draws the road and then the car inside one method (`_render`),
        # with no hook between the two and the class not ours to subclass (the env exists
        # already): the only place for a patch under the car is after its `_render_road`. So the
        # instance's `_render_road` is wrapped for this call only, and put back after it.
        own = vars(base)
        had, before = "_render_road" in own, own.get("_render_road")
        draw_road, placed = base._render_road, self.ground_patch

        def _render_road(zoom, translation, angle):
            draw_road(zoom, translation, angle)
            placed.draw_gymnasium(base, zoom, translation, angle)

        base._render_road = _render_road
        try:
            yield
        finally:
            if had:
                base._render_road = before
            else:
                del base._render_road
