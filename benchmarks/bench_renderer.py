"""Steps per second of advrl/CarRacing-v0 with the fast renderer vs gymnasium's own renderer.

Both envs replay the same recorded actions (a closed-loop mixed-driving script: along the track,
spins onto the grass, braking, random actions, see tests/envs/driving.py) in lockstep, in
interleaved chunks so that a busy machine slows both alike. Three runs:

- every frame rendered by each renderer;
- action repeat 8: the fast env skips drawing the first 7 sub-steps of each action
  (``env.unwrapped.skip_next_render()``), gymnasium draws all 8 (it has no way to skip);
- physics only (every render skipped), the floor under both.

Only `env.step` is timed (resets, on episode end, are not).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)  # for tests.envs.driving when run as a script

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import advrl  # noqa: E402, F401  (registers advrl/CarRacing-v0)
from tests.envs.driving import mixed_driving  # noqa: E402

ENV_ID = "advrl/CarRacing-v0"


def record_actions(n: int, seed: int) -> list[np.ndarray]:
    """n actions of the mixed-driving script, driven closed-loop on a physics-only env."""
    env = gym.make(ENV_ID, renderer="fast")
    env.reset(seed=seed)
    script = mixed_driving(env, seed)
    actions = []
    for _ in range(n):
        a = next(script)
        actions.append(a)
        env.unwrapped.skip_next_render()
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset(seed=seed)
    env.close()
    return actions


class Runner:
    """An env replaying `actions`; `run(k)` times the next k actions (each repeated `repeat`
    times, drawing only the last sub-step when `skip` is set, or none when `physics_only`)."""

    def __init__(
        self,
        renderer: str,
        actions: list,
        seed: int,
        repeat: int = 1,
        skip: bool = False,
        physics_only: bool = False,
    ):
        self.env = gym.make(ENV_ID, renderer=renderer)
        self.env.reset(seed=seed)
        self.actions, self.seed, self.repeat, self.skip, self.physics_only = (
            actions,
            seed,
            repeat,
            skip,
            physics_only,
        )
        self.i = 0
        self.seconds = 0.0
        self.steps = 0

    def run(self, k: int) -> None:
        env, u = self.env, self.env.unwrapped
        for a in self.actions[self.i : self.i + k]:
            done = False
            t0 = time.perf_counter()
            for j in range(self.repeat):
                if self.physics_only or (self.skip and j < self.repeat - 1):
                    u.skip_next_render()
                _, _, terminated, truncated, _ = env.step(a)
                self.steps += 1
                if terminated or truncated:
                    done = True
                    break
            self.seconds += time.perf_counter() - t0
            if done:
                env.reset(seed=self.seed)
        self.i += k

    @property
    def rate(self) -> float:
        return self.steps / self.seconds


def compare(title: str, a: Runner, b: Runner, n: int, chunk: int) -> float:
    """Run a and b over the same n actions in interleaved chunks; print steps/s; a's speed-up."""
    for start in range(0, n, chunk):
        k = min(chunk, n - start)
        a.run(k)
        b.run(k)
    ratio = a.rate / b.rate
    print(f"{title}\n  fast: {a.rate:9.1f} steps/s   gymnasium: {b.rate:7.1f} steps/s   ratio: {ratio:5.1f}x")
    return ratio


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=600, help="actions per run (default 600)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk", type=int, default=100, help="steps per interleaved chunk")
    args = p.parse_args(argv)
    print(
        "command:",
        shlex.join(
            [
                os.path.relpath(sys.executable),
                os.path.relpath(__file__),
                *(argv if argv is not None else sys.argv[1:]),
            ]
        ),
    )
    print(f"cpus: {os.cpu_count()}, load average: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")

    n = args.steps
    actions = record_actions(n, args.seed)
    compare(
        f"every frame rendered ({n} steps)",
        Runner("fast", actions, args.seed),
        Runner("gymnasium", actions, args.seed),
        n,
        args.chunk,
    )
    n8 = max(1, n // 8)
    compare(
        f"action repeat 8 ({n8} actions = {8 * n8} steps; fast draws 1 in 8, gymnasium all)",
        Runner("fast", actions, args.seed, repeat=8, skip=True),
        Runner("gymnasium", actions, args.seed, repeat=8),
        n8,
        max(1, args.chunk // 8),
    )
    phys = Runner("fast", actions, args.seed, physics_only=True)
    phys.run(n)
    print(f"physics only (no rendering): {phys.rate:9.1f} steps/s")


if __name__ == "__main__":
    main()
