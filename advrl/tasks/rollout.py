"""task=rollout: drive `rollout.episodes` episodes and report the env's speed.

Writes `rollout.json` in the run directory: returns, decisions, physics frames and
decisions/s and frames/s per episode (wall-clock, this process only).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from advrl.config.schema import Config
from advrl.envs.wrappers import make_agent_env
from advrl.io import atomic_write_json

log = logging.getLogger(__name__)
RESULT = ("rollout.json", ("episodes",))


def _actor(name: str, env):
    if name == "random":
        return lambda obs, info: env.action_space.sample()
    if name == "straight":
        return lambda obs, info: np.array([0.0, 0.5, 0.0], dtype=np.float32)
    if name == "expert":
        from advrl.policy.expert import PurePursuitExpert

        expert = PurePursuitExpert()
        return lambda obs, info: expert.act(env)
    raise ValueError(name)


def run(cfg: Config, run_dir: Path) -> dict:
    e = cfg.env
    env = make_agent_env(e.action_repeat, e.renderer, e.frame_stack, e.max_episode_steps)
    env.action_space.seed(cfg.seed)
    act = _actor(cfg.rollout.actor, env)
    episodes = []
    for ep in range(cfg.rollout.episodes):
        seed = cfg.seed + ep
        obs, info = env.reset(seed=seed)
        ret, decisions, frames = 0.0, 0, 0
        t0 = time.perf_counter()
        for _ in tqdm(range(cfg.rollout.max_decisions), desc=f"episode {ep} (seed {seed})", leave=False):
            obs, reward, terminated, truncated, info = env.step(act(obs, info))
            ret += float(reward)
            decisions += 1
            frames += int(info["frames"])
            if terminated or truncated:
                break
        dt = time.perf_counter() - t0
        episodes.append({"seed": seed, "return": ret, "decisions": decisions, "frames": frames,
                         "seconds": dt, "decisions_per_s": decisions / dt, "frames_per_s": frames / dt})
        log.info("seed %d: return %.1f, %d decisions, %.0f decisions/s, %.0f frames/s",
                 seed, ret, decisions, decisions / dt, frames / dt)
    env.close()
    summary = {
        "actor": cfg.rollout.actor, "renderer": e.renderer, "action_repeat": e.action_repeat,
        "episodes": episodes,
        "decisions_per_s": float(np.mean([x["decisions_per_s"] for x in episodes])),
        "frames_per_s": float(np.mean([x["frames_per_s"] for x in episodes])),
    }
    atomic_write_json(run_dir / RESULT[0], summary)
    print(f"rollout ({e.renderer} renderer, action repeat {e.action_repeat}): "
          f"{summary['decisions_per_s']:.0f} decisions/s, {summary['frames_per_s']:.0f} frames/s "
          f"-> {run_dir / 'rollout.json'}")
    return summary
