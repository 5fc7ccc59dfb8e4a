"""Steps per second of advrl/CarRacing-v0 with the fast renderer vs gymnasium's own renderer.

Both envs replay the same recorded actions (a closed-loop mixed-driving script: along the track,
spins onto the grass, braking, random actions, see tests/envs/driving.py) in one process. Three
runs:

- every frame rendered by each renderer;
- action repeat 8: the fast env skips drawing the first 7 sub-steps of each action
  (``env.unwrapped.skip_next_render()``), gymnasium draws all 8 (it has no way to skip);
- physics only (every render skipped), the floor under both.

Made to be fair on a busy machine: each run is repeated over several rounds (each from a reset on
the same seed); within a round the two envs take turns over chunks of the same actions (the
order of the pair alternating from chunk to chunk), so both see the same load. Each env's time
is measured as wall-clock (``time.perf_counter``) and as this process's CPU time
(``time.process_time``, which other processes' load barely moves); the rates and ratios reported
are the medians over the rounds. Each round starts with the fast renderer's process-wide caches
(dashboard, digits, car sprites) empty, as a fresh process would. Only `env.step` is timed (resets, on episode end, are not).
"""

from __future__ import annotations

import argparse
import os
import shlex
import statistics
import sys
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)  # for tests.envs.driving when run as a script

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import advrl  # noqa: E402, F401  (registers advrl/CarRacing-v0)
from advrl.envs.fast_renderer import clear_caches  # noqa: E402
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
        cull: bool = True,
    ):
        self.env = gym.make(ENV_ID, renderer=renderer)
        self.env.unwrapped.cull_ground = cull  # gymnasium's renderer: the same pixels either way
        self.renderer = renderer
        self.actions, self.seed, self.repeat = actions, seed, repeat
        self.skip, self.physics_only = skip, physics_only
        self.start_round()

    def start_round(self) -> None:
        """Back to the first action, from a reset; the clocks start again. The fast renderer's
        process-wide caches are emptied, so that no round replays what an earlier one cached."""
        if self.renderer == "fast":
            clear_caches()
        self.env.reset(seed=self.seed)
        self.i = 0
        self.wall = self.cpu = 0.0
        self.steps = 0

    def run(self, k: int) -> None:
        env, u = self.env, self.env.unwrapped
        wall, cpu = time.perf_counter, time.process_time
        for a in self.actions[self.i : self.i + k]:
            done = False
            t0, c0 = wall(), cpu()
            for j in range(self.repeat):
                if self.physics_only or (self.skip and j < self.repeat - 1):
                    u.skip_next_render()
                _, _, terminated, truncated, _ = env.step(a)
                self.steps += 1
                if terminated or truncated:
                    done = True
                    break
            self.cpu += cpu() - c0
            self.wall += wall() - t0
            if done:
                env.reset(seed=self.seed)
        self.i += k

    def rates(self) -> tuple[float, float]:
        """(wall-clock, CPU-time) steps per second over this round."""
        return self.steps / self.wall, self.steps / self.cpu


def compare(title: str, a: Runner, b: Runner, n: int, chunk: int, rounds: int,
            names: tuple[str, str] = ("fast", "gymnasium")) -> dict:
    """`rounds` rounds of a and b over the same n actions, in turns of `chunk` actions; prints
    and returns the medians of steps/s and of a's speed-up, wall-clock and CPU time."""
    per_round = []
    for _ in range(rounds):
        a.start_round()
        b.start_round()
        for c, start in enumerate(range(0, n, chunk)):
            k = min(chunk, n - start)
            for r in (a, b) if c % 2 == 0 else (b, a):
                r.run(k)
        (aw, ac), (bw, bc) = a.rates(), b.rates()
        per_round.append({"fast_wall": aw, "gym_wall": bw, "fast_cpu": ac, "gym_cpu": bc})
        per_round[-1].update(ratio_wall=aw / bw, ratio_cpu=ac / bc)
    med = {key: statistics.median(r[key] for r in per_round) for key in per_round[0]}
    print(title)
    for clock in ("wall", "cpu"):
        ratios = ", ".join(f"{r[f'ratio_{clock}']:.1f}" for r in per_round)
        print(
            f"  {clock + ':':5s} {names[0]} {med[f'fast_{clock}']:8.1f} steps/s   {names[1]} {med[f'gym_{clock}']:6.1f} steps/s"
            f"   ratio {med[f'ratio_{clock}']:5.1f}x   (rounds: {ratios})"
        )
    return med


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=600, help="actions per round (default 600)")
    p.add_argument("--rounds", type=int, default=3, help="rounds per run, medians reported (default 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk", type=int, default=50, help="steps per turn of each env (default 50)")
    args = p.parse_args(argv)
    argv = sys.argv[1:] if argv is None else argv
    print("command:", shlex.join([os.path.relpath(sys.executable), os.path.relpath(__file__), *argv]))
    print(f"cpus: {os.cpu_count()}, load average: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"{args.rounds} rounds of {args.steps} steps, turns of {args.chunk} steps; medians over rounds")

    n = args.steps
    actions = record_actions(n, args.seed)
    compare(
        f"every frame rendered ({n} steps)",
        Runner("fast", actions, args.seed),
        Runner("gymnasium", actions, args.seed),
        n,
        args.chunk,
        args.rounds,
    )
    n8 = max(1, n // 8)
    compare(
        f"action repeat 8 ({n8} actions = {8 * n8} steps; fast draws 1 in 8, gymnasium all)",
        Runner("fast", actions, args.seed, repeat=8, skip=True),
        Runner("gymnasium", actions, args.seed, repeat=8),
        n8,
        max(1, args.chunk // 8),
        args.rounds,
    )
    compare(
        f"gymnasium's renderer, every frame ({n} steps): the ground polygons its clip test skips left out first"
        f" (cull_ground, the default) against its own _render_road (the same pixels, tests/envs/test_gymnasium_cull.py)",
        Runner("gymnasium", actions, args.seed),
        Runner("gymnasium", actions, args.seed, cull=False),
        n,
        args.chunk,
        args.rounds,
        names=("culled", "gymnasium's own"),
    )
    phys = Runner("fast", actions, args.seed, physics_only=True)
    walls, cpus = [], []
    for _ in range(args.rounds):
        phys.start_round()
        phys.run(n)
        w, c = phys.rates()
        walls.append(w)
        cpus.append(c)
    print(
        f"physics only (no rendering): wall {statistics.median(walls):8.1f} steps/s,"
        f" cpu {statistics.median(cpus):8.1f} steps/s"
    )
    ground_patch(args.rounds)
    print(f"load average at the end: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")


def ground_patch(rounds: int, frames: int = 40) -> None:
    """One frame's draw with a 25 x 30 patch on the ground in view, against the same frame
    without it, for both renderers (the physical evaluation draws every frame this way)."""
    import math

    from advrl.envs.car_racing import CarRacingEnv

    patch = np.random.default_rng(0).uniform(-0.9, 0.9, (25, 30))
    for renderer in ("gymnasium", "fast"):
        env = CarRacingEnv(renderer=renderer)
        env.reset(seed=2)
        for _ in range(60):
            env.step(np.array([0.0, 0.3, 0.0]))
        cs = env.car_state()
        fwd = np.array([-math.sin(cs.heading), math.cos(cs.heading)])
        left = np.array([-fwd[1], fwd[0]])
        c = np.array([cs.x, cs.y]) + 25 * fwd + 16 * left
        phi = np.stack([c + 9 * fwd - 7.5 * left, c + 9 * fwd + 7.5 * left, c - 9 * fwd + 7.5 * left,
                        c - 9 * fwd - 7.5 * left])
        times = {}
        for name in ("without", "with"):
            env.set_ground_patch(patch, phi) if name == "with" else env.clear_ground_patch()
            samples = []
            for _ in range(rounds):
                t0 = time.perf_counter()
                for _ in range(frames):
                    env._render("state_pixels")
                samples.append((time.perf_counter() - t0) / frames)
            times[name] = statistics.median(samples) * 1e3
        env.close()
        print(f"ground patch ({renderer}): a frame {times['without']:.2f} ms without, {times['with']:.2f} ms with "
              f"the patch in view ({times['with'] / times['without']:.1f}x)")


if __name__ == "__main__":
    main()
