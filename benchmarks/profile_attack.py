"""Where one closed-loop iteration's time goes, at the default setting (+experiment=straight:
state objective, pose gradient, T 25, the shipped policy and world model).

    .venv/bin/python benchmarks/profile_attack.py [--iterations 20] [--policy a2c] [--threads 1]
        [--sort self_cpu_time_total] [--rows 30] [--cprofile] [--base]

Prints torch.profiler's operator table (the ops' self time, over ``--iterations`` iterations
after a warm-up) and, with ``--cprofile``, cProfile's functions by cumulative time. Measures, does
not assert. ``--base``: the iteration before the speed work (`benchmarks/base_attack.py`).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--policy", default="a2c")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--sort", default="self_cpu_time_total")
    ap.add_argument("--rows", type=int, default=30)
    ap.add_argument("--cprofile", action="store_true")
    ap.add_argument("--base", action="store_true", help="profile the iteration before the speed work")
    a = ap.parse_args()
    print("command:", " ".join([Path(sys.executable).name, *sys.argv]))
    import torch

    import benchmarks.base_attack as base
    from advrl.attack.optimise import AttackState, LossProblem, optimise_patch
    from benchmarks.bench_attack import build

    torch.set_num_threads(a.threads)
    setup, cfg = build(a.policy)
    window = setup.window()
    prob = setup.problem(window)
    if a.base:
        prob = LossProblem(prob, base.closed_loop_loss, "base")
    lr = 0.1

    def run(n):
        p0 = setup.initial_patch()
        st = AttackState(0, p0, p0.clone(), float("inf"), -1)
        return optimise_patch(prob, n, lr, st, progress=False)[1]

    run(3)  # warm-up
    if a.cprofile:
        import cProfile
        import pstats

        pr = cProfile.Profile()
        pr.enable()
        secs = run(a.iterations)
        pr.disable()
        print(f"{a.iterations} iterations in {secs:.2f} s ({1000 * secs / a.iterations:.1f} ms each, under cProfile)")
        pstats.Stats(pr).sort_stats("cumulative").print_stats(a.rows)
        return
    from torch.profiler import ProfilerActivity, profile, record_function

    with profile(activities=[ProfilerActivity.CPU], record_shapes=False) as prof:
        with record_function("iterations"):
            secs = run(a.iterations)
    print(f"{a.iterations} iterations in {secs:.2f} s ({1000 * secs / a.iterations:.1f} ms each, under the profiler)")
    print(prof.key_averages().table(sort_by=a.sort, row_limit=a.rows))
    window.close()


if __name__ == "__main__":
    main()
