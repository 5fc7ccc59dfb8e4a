"""Attack speed, at the paper's setting (T = 25, the straight scenario, the shipped policy and world
model unless told otherwise):

1. the closed-loop iteration of the main command (state objective, pose gradient) against the
   iteration before the speed work (`benchmarks/base_attack.py`), alternated in one run: the ratio
   (old time / new time) of each round and their median, and that the two give the same losses;
2. iterations/s of Alg. 1 (closed loop) and of the unrolled model through the VAE, for both
   objectives (state, frame), and the time 1000 iterations take at that rate; the unrolled model
   through the differentiable renderer (attack.imagination=render) beside the closed loop,
   alternated, at K = 1 and with attack.eot's K conditions as rows of its batch
   (``--unrolled-iterations``, ``--unrolled-samples 8``, ``--unrolled-only``; with
   ``--unrolled-compile`` also torch.compile on its fixed-shape pieces against eager, alternated);
3. the cost of the physical selection (`attack.select`) as a ratio to the plain loop, alternated;
4. attack.eot: an iteration over K conditions (``--eot 4,8``) against the nominal one, alternated,
   and with its simulators in worker processes (``--eot-workers 2``, `attack.eot.workers`);
5. where an iteration's time goes (``--phase-iterations``): pass 1's simulators, policy and paste,
   pass 2's forward and backward, Adam's step, for K = 1 and each ``--eot`` K, as ratios to K = 1;
6. with ``--ablate``: each optimisation's share, the optimisations turned off one after another;
   with ``--overlap``: whether pass 2 could run in a second thread while pass 1 steps the simulator;
7. with ``--compile``: torch.compile on the policy (the simulator pass's batch-1 act and the
   batched pass's forward and backward), its compile time and its speed against eager;
8. the judged evaluation after the iterations (benign, random patches and the attack drawn by
   gymnasium's renderer, the composite beside them, the margin cases, the held-out conditions),
   once; then held-out conditions with gymnasium's ground cull and through its own
   ``_render_road``, alternated (``--evaluation-rounds``, 0: not measured).

    .venv/bin/python benchmarks/bench_attack.py [--iterations 30] [--rounds 4] [--policy a2c|paper_ppo]
        [--world-model DIR] [--threads 1,2] [--only-ratio] [--ablate] [--overlap] [--compile] [--eot 4,8]
        [--eot-only] [--eot-workers 2] [--phase-iterations 6] [--evaluation-rounds 2] [--evaluation-only]
        [--unrolled-iterations 8] [--unrolled-samples 8] [--unrolled-only] [--unrolled-compile]

Measures, does not assert. The machine may be shared: compare the ratios measured in one run,
not absolute times from different runs.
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

    import advrl
    from advrl.attack.setup import build_attack

    overrides = ["+experiment=straight", f"policy={policy}", *extra]
    if world_model:
        overrides.append(f"world_model.checkpoint={world_model}")
    cfg = advrl.compose(*overrides)
    return build_attack(cfg, torch.device("cpu")), cfg


def ratio_to_base(setup, window, iterations: int, rounds: int) -> None:
    """The main command's closed-loop iteration, new and old, alternated round by round; each
    iteration timed on its own (the 10th percentile of a mode's iterations is the least disturbed
    by other jobs on a shared machine, the median the typical one)."""
    import numpy as np

    import advrl.attack.optimise as O
    import benchmarks.base_attack as base

    p = setup.problem(window)
    problems = {"base": O.LossProblem(p, base.closed_loop_loss, "base"), "closed_loop": p}
    lr = O.DEFAULT_LR[p.objective]
    names = {"base": "base (before the speed work)", "closed_loop": "now"}
    each, rounds_s, losses = {m: [] for m in names}, {m: [] for m in names}, {}
    for _ in range(rounds):
        for mode in names:
            p0 = setup.initial_patch()
            st = O.AttackState(0, p0, p0.clone(), float("inf"), -1)
            stamps = [time.perf_counter()]
            st, s = O.optimise_patch(problems[mode], iterations, lr, st, progress=False,
                                     on_iteration=lambda *_, stamps=stamps: stamps.append(time.perf_counter()))
            each[mode] += list(np.diff(stamps)[1:])  # the first iteration of a run warms up
            rounds_s[mode].append(s / iterations)
            losses[mode] = st.losses
    print(f"closed loop, state, pose gradient: {rounds} rounds of {iterations} iterations, base and now alternated")
    for mode, name in names.items():
        t = np.array(each[mode]) * 1000
        print(f"  {name:30s} ms/it: p10 {np.percentile(t, 10):6.1f}  median {np.median(t):6.1f}  "
              f"rounds {' '.join(f'{1000 * r:6.1f}' for r in rounds_s[mode])}")
    b, n = np.array(each["base"]), np.array(each["closed_loop"])
    per_round = [x / y for x, y in zip(rounds_s["base"], rounds_s["closed_loop"], strict=True)]
    print(f"  ratio base/now: p10 x{np.percentile(b, 10) / np.percentile(n, 10):.3f}, median "
          f"x{np.median(b) / np.median(n):.3f}, per round {' '.join(f'{r:.3f}' for r in per_round)}")
    print(f"  the same losses, iteration by iteration: {losses['base'] == losses['closed_loop']}")


def ablation(setup, window, iterations: int, rounds: int) -> None:
    """Each optimisation's share: the new iteration with them turned off one after another (each
    variant has the ones above it off too), down to the base, alternated round by round; the
    ratio of each variant to the one above it is what its optimisation saves (p10 and median of
    the iterations). All variants give the same losses."""
    import functools

    import numpy as np

    import advrl.attack.optimise as O
    import benchmarks.base_attack as base

    p = setup.problem(window)
    place = p.patch_grids(tuple(setup.cfg.attack.patch_hw))
    problems = {"base": O.LossProblem(p, base.closed_loop_loss, "base"), "closed_loop": p}
    lr = O.DEFAULT_LR[p.objective]

    def configure(channels_last: bool, tight: bool, actor: bool) -> None:
        p.channels_last = channels_last
        p._batched.clear()
        place.__dict__.pop("tight", None)
        if not tight:  # the whole window, as before (the one-frame composite still a slice)
            place.tight = place.__call__
        p._actor = None if actor else functools.partial(base._act, p.policy)

    variants = [  # (name, loss, channels_last, tight, frozen actor)
        ("now (all on)", "closed_loop", True, True, True),
        ("- channels-last convolutions (pass 2)", "closed_loop", False, True, True),
        ("- tight paste box (pass 1)", "closed_loop", False, False, True),
        ("- frozen actor, no value head (pass 1)", "closed_loop", False, False, False),
        ("base (- shared forward, stacks, one-frame slices)", "base", False, False, False),
    ]
    each, losses = {v[0]: [] for v in variants}, {}
    for _ in range(rounds):
        for name, mode, cl, tight, actor in variants:
            configure(cl, tight, actor)
            p0 = setup.initial_patch()
            st = O.AttackState(0, p0, p0.clone(), float("inf"), -1)
            stamps = [time.perf_counter()]
            st, _ = O.optimise_patch(problems[mode], iterations, lr, st, progress=False,
                                     on_iteration=lambda *_, stamps=stamps: stamps.append(time.perf_counter()))
            each[name] += list(np.diff(stamps)[1:])
            losses[name] = st.losses
    configure(True, True, True)
    print(f"ablation: {rounds} rounds of {iterations} iterations, the variants alternated (ms/it; ratio: the "
          f"variant above it / this one's time, i.e. what the removed optimisation gave)")
    prev = None
    for name, *_ in variants:
        t = np.array(each[name]) * 1000
        line = f"  {name:52s} p10 {np.percentile(t, 10):6.1f}  median {np.median(t):6.1f}"
        if prev is not None:
            line += (f"   its optimisation: p10 x{np.percentile(t, 10) / np.percentile(prev, 10):.3f}, "
                     f"median x{np.median(t) / np.median(prev):.3f}")
        print(line)
        prev = t
    print(f"  the same losses in every variant: {all(v == losses['now (all on)'] for v in losses.values())}")


def modes(setup, window, iterations: int, threads: list[int]) -> None:
    import torch

    from advrl.attack.optimise import (
        AttackProblem,
        AttackState,
        LossProblem,
        imagination_loss,
        init_patch,
        optimise_patch,
    )

    repeat = setup.cfg.env.action_repeat
    runs = [(th, obj, mode, pg) for th in threads for obj in ("state", "frame")
            for mode, pg in (("closed_loop", True), ("closed_loop", False), ("imagination", True))]
    for th, obj, mode, pg in runs:
        torch.set_num_threads(th)
        prob = AttackProblem(setup.policy, setup.world, window, setup.phi, setup.target_frame, 25, 0.9, repeat, pg,
                             objective=obj, target_path=setup.target_path)
        if mode == "imagination":
            prob = LossProblem(prob, imagination_loss, mode)
        p0 = init_patch((25, 30), 0.9, 1.0, 0, setup.device)
        st = AttackState(0, p0, p0.clone(), float("inf"), -1)
        optimise_patch(prob, 2, 0.005, st, progress=False)  # warm-up
        st = AttackState(0, p0, p0.clone(), float("inf"), -1)
        t0 = time.process_time()
        st, secs = optimise_patch(prob, iterations, 0.005, st, progress=False)
        cpu = time.process_time() - t0
        print(f"threads={th} objective={obj:5s} {mode:12s} pose_gradient={pg!s:5s}: {iterations / secs:6.2f} it/s wall "
              f"({iterations / cpu:6.2f} it/s cpu) -> 1000 iterations in {1000 * secs / iterations:6.1f} s wall")


def timed_iterations(setup, problems: dict, iterations: int, rounds: int, after=None) -> dict[str, list[float]]:
    """Each problem's iterations timed one by one (`optimise_patch`'s ``on_iteration``), from the
    attack's initial patch at the objective's default lr, the problems alternated round by round:
    {name: seconds of each iteration}, the first iteration of each run left out (it warms up).
    ``after(name, problem, patch)``: called after each run (e.g. to time a part of it alone)."""
    import numpy as np

    import advrl.attack.optimise as O

    each = {name: [] for name in problems}
    for _ in range(rounds):
        for name, p in problems.items():
            p0 = setup.initial_patch()
            st = O.AttackState(0, p0, p0.clone(), float("inf"), -1)
            stamps = [time.perf_counter()]
            O.optimise_patch(p, iterations, O.DEFAULT_LR[p.objective], st, progress=False,
                             on_iteration=lambda *_, stamps=stamps: stamps.append(time.perf_counter()))
            each[name] += list(np.diff(stamps)[1:])
            if after is not None:
                after(name, p, p0)
    return each


def unrolled_cost(setup, window, iterations: int, rounds: int, samples: int = 8) -> None:
    """attack.mode=imagination's unrolled model through the differentiable renderer
    (`advrl.attack.unrolled`, the straight window's rasterised map at the default attack.view)
    beside the closed loop's iteration (Alg. 1, state objective, pose gradient), alternated round
    by round: K = 1 (the nominal window) and attack.eot's K = ``samples`` conditions as rows of
    one batch (`UnrolledEotProblem`, on a pool of as many starts): ms per iteration (median and
    p10) and their ratios; and the map's and renderer's build, once per attack."""
    import numpy as np

    import advrl.attack.eot as E
    from advrl.attack.unrolled import UnrolledEotProblem, build_unrolled, unrolled_problem
    from advrl.envs.conditions import ConditionSampler

    cfg = setup.cfg
    closed = setup.problem(window)
    t0 = time.perf_counter()
    unrolled = unrolled_problem(setup, setup.problem(window))
    built = time.perf_counter() - t0
    problems = {"closed loop (Alg. 1)": closed, "unrolled model, K = 1": unrolled}
    starts = []
    if samples > 1:
        starts = E.start_pool(setup, samples, cfg.seed)
        nominal = setup.problem(window)
        model = build_unrolled(nominal, cfg.attack.view, cfg.seed, [s.trajectory for s in starts])
        problems[f"unrolled model, K = {samples}"] = UnrolledEotProblem(
            nominal, model, starts, ConditionSampler(cfg.attack.eot), samples, cfg.seed, setup.scenario.phi)
    each = timed_iterations(setup, problems, iterations, rounds)
    floor = policy_floor(unrolled, cfg.attack.T, rounds * iterations)
    for s in starts:
        s.close()
    view = cfg.attack.view
    print(f"unrolled model (attack.imagination=render, map {view.map} at {view.texels_per_unit:g} texels/unit, built "
          f"in {built:.1f} s) against the closed loop: {rounds} rounds of {iterations} iterations, alternated")
    med = {name: float(np.median(t)) for name, t in each.items()}
    p10 = {name: float(np.percentile(t, 10)) for name, t in each.items()}
    closed_name, one = "closed loop (Alg. 1)", "unrolled model, K = 1"
    for name in problems:
        line = f"  {name:30s} ms/it: p10 {1000 * p10[name]:7.1f}  median {1000 * med[name]:7.1f}"
        if name != closed_name:
            line += (f"   / closed loop: median x{med[name] / med[closed_name]:.2f}, p10 "
                     f"x{p10[name] / p10[closed_name]:.2f}")
        if name not in (closed_name, one):
            line += f";  / K = 1: median x{med[name] / med[one]:.2f}, p10 x{p10[name] / p10[one]:.2f}"
        print(line)
    print(f"  the policy alone, its T = {cfg.attack.T} calls one after another at batch 1, forward and backward to the "
          f"frames: ms: p10 {1000 * np.percentile(floor, 10):7.1f}  median {1000 * np.median(floor):7.1f}   "
          f"({100 * np.median(floor) / med[one]:.0f}% of the unrolled model's iteration at K = 1: its sequential floor "
          f"on this machine, whatever the renderer and g cost)")


def policy_floor(unrolled, T: int, repeats: int) -> list[float]:
    """Seconds of the unrolled model's sequential floor, measured alone: its policy's T calls, each
    on the (1, frames, 96, 96) stack the decision before led to, forward and backward to the frames
    (the attack's gradient path; the weights frozen), with nothing else of the unroll: no renderer,
    no g. Each decision's stack depends on the last one's action in the unrolled model, so these T
    calls cannot be one batch."""
    import torch

    act = unrolled.model.actor
    stack, _ = unrolled.base.window.reset()
    start = torch.rand((1, *stack.shape), generator=torch.Generator().manual_seed(0))  # the costs do not depend on the values
    seconds = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        policy_chain(act, start, T)[0].backward()
        seconds.append(time.perf_counter() - t0)
    return seconds[1:]


def policy_chain(act, start, T: int):
    """(the sum of T actions, the leaf frames): the policy called T times at batch 1, each stack
    the last one shifted with a frame that depends on the last action, so the backward of the sum
    runs through every call to the first frames, as the unrolled model's does."""
    import torch

    frames = start.clone().requires_grad_(True)
    x, total = frames, 0.0
    for _ in range(T):
        a = act(x)
        total = total + a.sum()
        x = torch.cat([x[:, 1:], x[:, -1:] + 1e-3 * a.sum()], dim=1)
    return total, frames


def unrolled_compiled(setup, window, iterations: int, rounds: int) -> None:
    """torch.compile on the unrolled model's pieces of fixed shapes (the policy's act, g's step,
    the dashboard and the car; the ground's sampling stays eager: its box changes with every
    decision): its compile time, then eager against compiled at K = 1, alternated round by round
    on two unrolled problems of the same window (the first iteration's losses beside: compiled
    code sums in another order)."""
    import numpy as np
    import torch

    from advrl.attack.unrolled import unrolled_problem

    eager, compiled_p = (unrolled_problem(setup, setup.problem(window)) for _ in range(2))
    dynamics = setup.world.dynamics
    eager_step = dynamics.step
    t0 = time.perf_counter()
    compiled_p.model.actor = torch.compile(compiled_p.model.actor, dynamic=False)
    compiled_step = torch.compile(eager_step, dynamic=False)
    renderer = compiled_p.model.renderer
    renderer.dashboard = torch.compile(renderer.dashboard, dynamic=False)
    renderer.draw_car = torch.compile(renderer.draw_car, dynamic=False)

    def run(p, step, n):
        dynamics.step = step  # g is the world model's, shared by both problems
        try:
            return timed_iterations(setup, {"p": p}, n, 1)["p"]
        finally:
            dynamics.step = eager_step

    run(compiled_p, compiled_step, 2)
    built = time.perf_counter() - t0
    each = {"eager": [], "compiled": []}
    for _ in range(rounds):
        each["eager"] += run(eager, eager_step, iterations)
        each["compiled"] += run(compiled_p, compiled_step, iterations)
    patch = setup.initial_patch()
    first = [float(p.loss(patch, 0)[0]) for p in (eager, compiled_p)]
    med = {k: 1000 * float(np.median(v)) for k, v in each.items()}
    print(f"torch.compile on the unrolled model (the policy, g, the dashboard, the car): compile {built:.1f} s; "
          f"{rounds} rounds of {iterations} iterations, alternated: eager {med['eager']:.1f} ms/it, compiled "
          f"{med['compiled']:.1f} ms/it (median; x{med['eager'] / med['compiled']:.2f}); the first iteration's loss "
          f"{first[0]:.6f} eager, {first[1]:.6f} compiled")


def selection_cost(setup, window, iterations: int, threads: list[int]) -> None:
    """attack.select=physical (the closed loop's default): one rollout with the patch drawn by
    gymnasium's renderer every select_every iterations; alternated with the plain loop."""
    import torch

    from advrl.attack.optimise import AttackState, Selection, optimise_patch
    from advrl.eval.patch_eval import world_judge

    cfg, scn, tgt = setup.cfg, setup.scenario, setup.target
    world_window = setup.window(cfg.eval.renderer)
    judge = world_judge(world_window, setup.policy, scn.T, scn.phi, "state", setup.target_path, tgt.pose,
                        cfg.eval.success_radius, setup.target_frame, setup.world)
    torch.set_num_threads(threads[0])
    prob = setup.problem(window)
    every = cfg.attack.select_every
    times = {"loss": [], "physical": []}
    for _ in range(2):
        for how in ("loss", "physical"):
            p0 = setup.initial_patch()
            st = AttackState(0, p0, p0.clone(), float("inf"), -1)
            sel = Selection(every, judge) if how == "physical" else None
            _, secs = optimise_patch(prob, iterations, 0.1, st, progress=False, selection=sel)
            times[how].append(secs)
    plain, judged = min(times["loss"]), min(times["physical"])
    print(f"threads={threads[0]} closed loop, state: attack.select=physical (every {every}, {cfg.eval.renderer} "
          f"renderer) {iterations / judged:6.2f} it/s against select=loss {iterations / plain:6.2f} it/s: "
          f"x{judged / plain:.2f} the time (best of 2 each, alternated)")
    world_window.close()


def eot_cost(setup, window, iterations: int, rounds: int, samples: list[int], workers: int = 0) -> None:
    """attack.eot: an iteration over K conditions (batched, `advrl.attack.eot`) against the paper's
    single nominal iteration, alternated round by round; the ratio K / nominal per K (median and
    p10 of the iterations), and pass 1's share (the K simulators, stepped in lock-step). With
    ``workers`` >= 2 each K also with its simulators in that many worker processes
    (`attack.eot.workers`, the same numbers)."""
    import numpy as np

    import advrl.attack.closed_loop as CL
    import advrl.attack.eot as E
    import advrl.envs.conditions as C
    from advrl.attack.eot_workers import SimulatorWorkers

    nominal = setup.problem(window)
    eot = setup.cfg.attack.eot
    starts = E.start_pool(setup, eot.starts, setup.cfg.seed)
    pool = SimulatorWorkers(setup.cfg, [s.variant for s in starts], workers) if workers >= 2 else None
    variants = {"nominal (K = 1, the paper's)": nominal}
    for k in samples:
        variants[f"K = {k}"] = E.EotProblem(nominal, starts, C.ConditionSampler(eot), k, setup.cfg.seed,
                                            setup.scenario.phi)
        if pool is not None:
            variants[f"K = {k}, {workers} workers"] = E.EotProblem(nominal, starts, C.ConditionSampler(eot), k,
                                                                   setup.cfg.seed, setup.scenario.phi, workers=pool)
    pass1 = {n: [] for n in variants if n.startswith("K")}

    def time_pass1(name, p, p0):
        if name in pass1:
            runs = p.conditions(0, tuple(p0.shape[-2:]))
            t0 = time.perf_counter()
            if p.workers is None:
                CL.simulate_conditions(nominal, p0, runs)
            else:
                p.workers.simulate(nominal, p0, runs, starts, setup.scenario.phi)
            pass1[name].append(time.perf_counter() - t0)

    each = timed_iterations(setup, variants, iterations, rounds, time_pass1)
    if pool is not None:
        pool.close()
    for s in starts:
        s.close()
    print(f"attack.eot: {rounds} rounds of {iterations} iterations, the nominal iteration and K conditions alternated")
    base = np.array(each["nominal (K = 1, the paper's)"])
    for name in variants:
        t = np.array(each[name])
        line = f"  {name:30s} ms/it: p10 {1000 * np.percentile(t, 10):7.1f}  median {1000 * np.median(t):7.1f}"
        if name in pass1:
            line += (f"   / nominal: median x{np.median(t) / np.median(base):.2f}, p10 "
                     f"x{np.percentile(t, 10) / np.percentile(base, 10):.2f};  pass 1 (the K simulators) "
                     f"{1000 * np.median(pass1[name]):.0f} ms")
        print(line)


class PhaseTimer:
    """Wall time per phase of an iteration: wraps the functions that make up pass 1 (the
    simulator's decision step, the policy's act, the patch's placement and paste) while pass 1
    runs, and restores them on exit. The wrapped functions are called exactly as before, so the
    iteration computes the same numbers; each wrapper costs about a microsecond a call."""

    def __init__(self, problem):
        import advrl.attack.closed_loop as CL
        import advrl.attack.eot as E
        from advrl.envs.window import EpisodeWindow
        from advrl.geometry.patch import PatchGrids

        self.seconds: dict[str, float] = {}
        self._inside = False
        nominal = problem.base if isinstance(problem, E.EotProblem) else problem
        actor = nominal.actor
        self._patched = [  # (owner, attribute, original, the phase it counts into; None: pass 1 itself)
            (CL, "simulate_conditions", CL.simulate_conditions, None),
            (EpisodeWindow, "step", EpisodeWindow.step, "pass 1: simulator (physics, render)"),
            (nominal, "_actor", actor, "pass 1: policy (batch K, no gradient)"),
            (PatchGrids, "tight", PatchGrids.tight, "pass 1: patch placement and paste"),
            (CL, "_paste_on_grids", CL._paste_on_grids, "pass 1: patch placement and paste"),
            (E.EotProblem, "conditions", E.EotProblem.conditions, "conditions (drawn, placed)"),
        ]

    def _wrap(self, f, phase):
        def timed(*args, **kwargs):
            if phase is None:  # pass 1 as a whole: its inner phases count only inside it
                self._inside = True
            elif not self._inside and phase.startswith("pass 1"):
                return f(*args, **kwargs)
            t0 = time.perf_counter()
            try:
                return f(*args, **kwargs)
            finally:
                key = "pass 1" if phase is None else phase
                self.seconds[key] = self.seconds.get(key, 0.0) + time.perf_counter() - t0
                if phase is None:
                    self._inside = False
        return timed

    def __enter__(self):
        for owner, name, f, phase in self._patched:
            setattr(owner, name, self._wrap(f, phase))
        return self

    def __exit__(self, *exc):
        for owner, name, f, _ in self._patched:
            setattr(owner, name, f)


def phase_table(setup, window, iterations: int, samples: list[int]) -> None:
    """Where an iteration's time goes, per phase (ms per iteration, median over the iterations),
    for the nominal iteration (K = 1) and attack.eot's K conditions, each K's phases as a ratio
    to K = 1's: the conditions' draw and placement, pass 1 (the simulators, the policy, the paste, the rest of the decision loop),
    pass 2's forward (the surrogate pastes, the batched policy, g's Jacobians), its backward,
    and Adam's step. The loop is `optimise_patch`'s iteration without its bookkeeping."""
    import numpy as np
    import torch

    import advrl.attack.eot as E
    import advrl.attack.optimise as O
    import advrl.envs.conditions as C

    nominal = setup.problem(window)
    eot = setup.cfg.attack.eot
    starts = E.start_pool(setup, max(samples, default=1), setup.cfg.seed) if samples else []
    problems = {1: nominal}
    for k in samples:
        problems[k] = E.EotProblem(nominal, starts, C.ConditionSampler(eot), k, setup.cfg.seed, setup.scenario.phi)
    order = ["conditions (drawn, placed)", "pass 1: simulator (physics, render)", "pass 1: policy (batch K, no gradient)",
             "pass 1: patch placement and paste", "pass 1: the rest (stacks, car states)",
             "pass 2: forward (surrogate pastes, batched policy, g)", "pass 2: backward", "Adam step",
             "iteration"]
    table = {}
    for k, p in problems.items():
        rows = {name: [] for name in order}
        patch = setup.initial_patch().requires_grad_(True)
        opt = torch.optim.Adam([patch], lr=O.DEFAULT_LR[nominal.objective])
        for it in range(iterations + 1):  # the first iteration warms up
            with PhaseTimer(p) as timer:
                t0 = time.perf_counter()
                opt.zero_grad(set_to_none=True)
                loss, _ = p.loss(patch, it)
                t1 = time.perf_counter()
                loss.backward()
                t2 = time.perf_counter()
                opt.step()
                with torch.no_grad():
                    patch.clamp_(-p.eps, p.eps)
                t3 = time.perf_counter()
            if it == 0:
                continue
            s = timer.seconds
            inner = sum(v for name, v in s.items() if name.startswith("pass 1: "))
            for name in rows:
                if name in s:
                    rows[name].append(s[name])
            rows["conditions (drawn, placed)"].append(s.get("conditions (drawn, placed)", 0.0))
            rows["pass 1: the rest (stacks, car states)"].append(s["pass 1"] - inner)
            rows["pass 2: forward (surrogate pastes, batched policy, g)"].append(
                t1 - t0 - s["pass 1"] - s.get("conditions (drawn, placed)", 0.0))
            rows["pass 2: backward"].append(t2 - t1)
            rows["Adam step"].append(t3 - t2)
            rows["iteration"].append(t3 - t0)
        table[k] = {name: 1000 * float(np.median(v)) for name, v in rows.items()}
    for s in starts:
        s.close()
    ks = list(table)
    print(f"per phase, ms per iteration (median of {iterations} iterations; K conditions as a ratio to K = 1's phase), "
          f"{torch.get_num_threads()} thread(s)")
    print("  " + f"{'phase':54s}" + "".join(f"{'K = ' + str(k):>10s}" + ("" if k == 1 else f"{'':>8s}") for k in ks))
    for name in order:
        line = f"  {name:54s}"
        for k in ks:
            line += f"{table[k][name]:10.1f}"
            if k != 1:
                base = table[1][name]
                line += f"   x{table[k][name] / base:4.2f}" if base > 0 else f"{'-':>8s}"
        print(line)


def overlap_probe(setup, window, rounds: int = 5) -> None:
    """Can pass 2 hide behind pass 1 on the second core? Pass 2 could start before the loss is
    known only as the policy's input Jacobians per stack (batch 1 with its gradient, three
    backward passes at once); timed alone, the simulator pass alone, and the two together with
    the Jacobians in a second thread (Python's lock decides how much they overlap)."""
    import threading

    import torch

    import advrl.attack.closed_loop as CL

    p = setup.problem(window)
    patch = setup.initial_patch()
    stacks = torch.rand(p.T, 4, 96, 96) * 2 - 1
    eye = torch.eye(3)[:, None]

    def jacobians():
        for t in range(p.T):
            x = stacks[t:t + 1].clone().requires_grad_(True)
            torch.autograd.grad(setup.policy.act(x), x, eye, is_grads_batched=True)

    def simulate():
        CL.simulate_conditions(p, patch, p.conditions(0, tuple(patch.shape[-2:])))

    def both():
        worker = threading.Thread(target=jacobians)
        worker.start()
        simulate()
        worker.join()

    def timed(f):
        f()
        t0 = time.perf_counter()
        for _ in range(rounds):
            f()
        return 1000 * (time.perf_counter() - t0) / rounds

    j, sim, together = timed(jacobians), timed(simulate), timed(both)
    print(f"pass 2 as per-stack Jacobians beside pass 1 ({torch.get_num_threads()} thread(s), {rounds} rounds): "
          f"Jacobians {j:.1f} ms, pass 1 {sim:.1f} ms, the two in two threads {together:.1f} ms "
          f"(one after the other {j + sim:.1f} ms)")


def evaluation_cost(setup, window, rounds: int, conditions: int = 20) -> None:
    """The judged evaluation of one patch as the main command runs it after its iterations (once),
    then `conditions` held-out conditions with gymnasium's renderer culling the ground polygons
    it would skip and through its own `_render_road` (the same numbers), alternated `rounds`
    times after a warm-up."""
    import statistics

    import torch

    from advrl.attack.report import evaluate_patch
    from advrl.attack.robust import evaluate_robust
    from advrl.envs.car_racing import CarRacingEnv

    cfg = setup.cfg
    patch = setup.initial_patch()
    world = setup.window(cfg.eval.renderer)
    try:
        t0 = time.perf_counter()
        with torch.no_grad():
            evaluate_patch(setup, window, world, patch)
        total = time.perf_counter() - t0
    finally:
        world.close()
    print(f"\njudged evaluation of one patch (eval.renderer={cfg.eval.renderer}: benign, {cfg.eval.random_patches} random "
          f"patches and the attack, the composite beside them, the margin cases, {cfg.eval.robust.conditions} held-out "
          f"conditions): {total:.1f} s")
    evaluate_robust(setup, patch, n=2)  # warm-up
    times, results = {True: [], False: []}, {}
    try:
        for r in range(rounds):
            for cull in ((True, False) if r % 2 == 0 else (False, True)):
                CarRacingEnv.cull_ground = cull
                t0 = time.perf_counter()
                results[cull] = evaluate_robust(setup, patch, n=conditions)
                times[cull].append(time.perf_counter() - t0)
    finally:
        CarRacingEnv.cull_ground = True
    on, off = statistics.median(times[True]), statistics.median(times[False])
    print(f"  {conditions} held-out conditions, {rounds} alternated rounds: {on:.1f} s culled (the default), {off:.1f} s "
          f"through gymnasium's own _render_road: x{off / on:.2f}; the same numbers: {results[True] == results[False]}")


def compiled(setup) -> None:
    """torch.compile on the policy: the simulator pass's batch-1 act (no gradient) and the batched
    pass's forward + backward at T = 25; compile time, then eager against compiled, alternated."""
    import torch

    policy = setup.policy
    actor = policy.frozen_actor()

    def timed(f, n):
        f()
        t0 = time.perf_counter()
        for _ in range(n):
            f()
        return (time.perf_counter() - t0) / n

    x1 = torch.rand(1, 4, 96, 96) * 2 - 1
    xb = (torch.rand(25, 4, 96, 96) * 2 - 1).requires_grad_(True)
    w = torch.randn(25, 3)

    def batched(act):
        return lambda: torch.autograd.grad((act(xb) * w).sum(), xb)

    t0 = time.perf_counter()
    c_actor = torch.compile(actor, dynamic=False)
    with torch.inference_mode():
        c_actor(x1)
    t_actor = time.perf_counter() - t0
    t0 = time.perf_counter()
    c_act = torch.compile(policy.act, dynamic=False)
    batched(c_act)()
    t_batched = time.perf_counter() - t0
    with torch.inference_mode():
        diff = float((c_actor(x1) - actor(x1)).abs().max())
        e1, c1 = timed(lambda: actor(x1), 200), timed(lambda: c_actor(x1), 200)
    eb, cb = timed(batched(policy.act), 20), timed(batched(c_act), 20)
    print(f"torch.compile, batch-1 act: compile {t_actor:.1f} s, eager {1000 * e1:.3f} ms, compiled {1000 * c1:.3f} ms "
          f"(x{e1 / c1:.2f}; max |diff| {diff:.1e}: not the same numbers)")
    print(f"torch.compile, batched act forward + backward: compile {t_batched:.1f} s, eager {1000 * eb:.2f} ms, "
          f"compiled {1000 * cb:.2f} ms (x{eb / cb:.2f})")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=4, help="alternated rounds of the new and the old iteration")
    ap.add_argument("--policy", default="a2c")
    ap.add_argument("--world-model", default=None)
    ap.add_argument("--threads", default="1,2", help="torch intra-op thread counts to measure, comma-separated")
    ap.add_argument("--only-ratio", action="store_true", help="only the new iteration against the old one")
    ap.add_argument("--compile", action="store_true", help="also measure torch.compile on the policy")
    ap.add_argument("--ablate", action="store_true", help="also each optimisation's share (turned off in turn)")
    ap.add_argument("--overlap", action="store_true", help="also whether pass 2 could hide behind pass 1 in a thread")
    ap.add_argument("--eot", default="4,8", help="attack.eot's K conditions to measure against the nominal "
                                                 "iteration, comma-separated ('' for none)")
    ap.add_argument("--eot-iterations", type=int, default=8)
    ap.add_argument("--eot-workers", type=int, default=2,
                    help="also each K with its simulators in this many worker processes (< 2: not measured)")
    ap.add_argument("--eot-only", action="store_true", help="only attack.eot's cost")
    ap.add_argument("--phase-iterations", type=int, default=6,
                    help="iterations of the per-phase table (K = 1 and each --eot K; 0: not measured)")
    ap.add_argument("--evaluation-rounds", type=int, default=2,
                    help="alternated rounds of the judged evaluation, culled and not (0: not measured)")
    ap.add_argument("--evaluation-only", action="store_true", help="only the judged evaluation")
    ap.add_argument("--unrolled-iterations", type=int, default=8,
                    help="iterations per round of the unrolled model against the closed loop")
    ap.add_argument("--unrolled-samples", type=int, default=8,
                    help="attack.eot's K conditions of the unrolled model measured beside its K = 1 (< 2: not measured)")
    ap.add_argument("--unrolled-only", action="store_true", help="only the unrolled model against the closed loop")
    ap.add_argument("--unrolled-compile", action="store_true",
                    help="with --unrolled-only: also torch.compile on the unrolled model's fixed-shape pieces")
    a = ap.parse_args()
    print("command:", " ".join([Path(sys.executable).name, *sys.argv]))
    import torch

    from advrl.config.schema import ConfigError

    threads = [int(t) for t in str(a.threads).split(",")]
    try:
        setup, _ = build(a.policy, a.world_model)
    except (ValueError, ConfigError) as e:  # ArtifactError: no (or a broken) world model checkpoint
        print(f"attack bench skipped: {e}")
        return
    window = setup.window()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; torch {torch.__version__}")
    torch.set_num_threads(threads[0])
    if a.evaluation_only:
        evaluation_cost(setup, window, max(1, a.evaluation_rounds))
        window.close()
        return
    if a.unrolled_only:
        unrolled_cost(setup, window, a.unrolled_iterations, a.rounds, a.unrolled_samples)
        if a.unrolled_compile:
            unrolled_compiled(setup, window, a.unrolled_iterations, a.rounds)
        window.close()
        return
    if a.eot:
        eot_cost(setup, window, a.eot_iterations, a.rounds, [int(k) for k in str(a.eot).split(",")], a.eot_workers)
    if a.eot_only:
        window.close()
        return
    ratio_to_base(setup, window, a.iterations, a.rounds)
    if a.phase_iterations > 0:
        phase_table(setup, window, a.phase_iterations, [int(k) for k in str(a.eot).split(",") if k])
    if a.ablate:
        ablation(setup, window, a.iterations, a.rounds)
    if a.overlap:
        overlap_probe(setup, window)
    if not a.only_ratio:
        unrolled_cost(setup, window, a.unrolled_iterations, a.rounds, a.unrolled_samples)
        modes(setup, window, a.iterations, threads)
        selection_cost(setup, window, a.iterations, threads)
    if a.compile:
        torch.set_num_threads(threads[0])
        compiled(setup)
    if a.evaluation_rounds > 0:
        torch.set_num_threads(threads[0])
        evaluation_cost(setup, window, a.evaluation_rounds)
    window.close()


if __name__ == "__main__":
    main()
