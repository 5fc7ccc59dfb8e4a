"""Attack speed: iterations/s of Alg. 1 (closed loop) and of the unrolled model at the paper's
setting (T = 25, the straight scenario), for both objectives (state, frame), and the time 1000
iterations take at that rate; then the cost of the physical selection (`attack.select`) as a
ratio to the plain loop, measured in the same run.

    .venv/bin/python benchmarks/bench_attack.py [--iterations 50] [--policy a2c|paper_ppo]
        [--world-model DIR] [--threads 1,2]

Uses the shipped policy and world model unless told otherwise. Measures, does not assert.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def build(policy: str = "a2c", world_model: str | None = None, *extra: str):
    """(the attack's setup, its config) for +experiment=straight with this policy, on the CPU."""
    import torch
    from hydra import compose, initialize_config_dir

    from advrl.attack.setup import build_attack
    from advrl.config.schema import register_configs, validate

    register_configs()
    overrides = ["+experiment=straight", f"policy={policy}", *extra]
    if world_model:
        overrides.append(f"world_model.checkpoint={world_model}")
    with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "conf"), version_base="1.3"):
        cfg = validate(compose(config_name="config", overrides=overrides))
    return build_attack(cfg, torch.device("cpu")), cfg


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--policy", default="a2c")
    ap.add_argument("--world-model", default=None)
    ap.add_argument("--threads", default="1,2", help="torch intra-op thread counts to measure, comma-separated")
    a = ap.parse_args()
    print("command:", " ".join([Path(sys.executable).name, *sys.argv]))
    import torch
    from hydra import compose, initialize_config_dir

    from advrl.attack.optimise import AttackProblem, AttackState, init_patch, optimise_patch
    from advrl.attack.setup import build_attack
    from advrl.config.schema import ConfigError, register_configs, validate

    threads = [int(t) for t in str(a.threads).split(",")]
    register_configs()
    overrides = ["+experiment=straight", f"policy={a.policy}"]
    if a.world_model:
        overrides.append(f"world_model.checkpoint={a.world_model}")
    with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "conf"), version_base="1.3"):
        cfg = validate(compose(config_name="config", overrides=overrides))
    dev = torch.device("cpu")
    try:
        setup = build_attack(cfg, dev)
    except (ValueError, ConfigError) as e:  # ArtifactError: no (or a broken) world model checkpoint
        print(f"attack bench skipped: {e}")
        return
    policy, world, scn, tgt = setup.policy, setup.world, setup.scenario, setup.target
    path, phi, target = setup.target_path, setup.phi, setup.target_frame
    window = setup.window()
    repeat = cfg.env.action_repeat
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    runs = [(th, obj, mode, pg) for th in threads for obj in ("state", "frame")
            for mode, pg in (("closed_loop", True), ("closed_loop", False), ("imagination", True))]
    for th, obj, mode, pg in runs:
        torch.set_num_threads(th)
        prob = AttackProblem(policy, world, window, phi, target, 25, 0.9, repeat, pg, objective=obj,
                             target_path=path)
        p0 = init_patch((25, 30), 0.9, 1.0, 0, dev)
        st = AttackState(0, p0, p0.clone(), float("inf"), -1)
        optimise_patch(prob, mode, 2, 0.005, st, progress=False)  # warm-up
        st = AttackState(0, p0, p0.clone(), float("inf"), -1)
        t0 = time.process_time()
        st, secs = optimise_patch(prob, mode, a.iterations, 0.005, st, progress=False)
        cpu = time.process_time() - t0
        print(f"threads={th} objective={obj:5s} {mode:12s} pose_gradient={pg!s:5s}: {a.iterations / secs:6.2f} it/s wall ({a.iterations / cpu:6.2f} "
              f"it/s cpu) -> 1000 iterations in {1000 * secs / a.iterations:6.1f} s wall")
    # the physical selection (attack.select=physical, the closed loop's default): one rollout with
    # the patch drawn by gymnasium's renderer every select_every iterations; alternated with the
    # plain loop so both see the same machine
    from advrl.attack.optimise import Selection
    from advrl.eval.patch_eval import world_judge

    world_window = setup.window(cfg.eval.renderer)
    judge = world_judge(world_window, policy, scn.T, scn.phi, "state", path, tgt.pose,
                        cfg.eval.success_radius, target, world)
    torch.set_num_threads(threads[0])
    prob = AttackProblem(policy, world, window, phi, target, 25, 0.9, repeat, True, objective="state",
                         target_path=path)
    every = cfg.attack.select_every
    times = {"loss": [], "physical": []}
    for _ in range(2):
        for how in ("loss", "physical"):
            p0 = init_patch((25, 30), 0.9, 1.0, 0, dev)
            st = AttackState(0, p0, p0.clone(), float("inf"), -1)
            sel = Selection(every, judge) if how == "physical" else None
            _, secs = optimise_patch(prob, "closed_loop", a.iterations, 0.1, st, progress=False, selection=sel)
            times[how].append(secs)
    plain, judged = min(times["loss"]), min(times["physical"])
    print(f"threads={threads[0]} closed loop, state: attack.select=physical (every {every}, {cfg.eval.renderer} "
          f"renderer) {a.iterations / judged:6.2f} it/s against select=loss {a.iterations / plain:6.2f} it/s: "
          f"x{judged / plain:.2f} the time (best of 2 each, alternated)")
    world_window.close()
    window.close()


if __name__ == "__main__":
    main()
