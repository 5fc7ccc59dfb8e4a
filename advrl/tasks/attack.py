"""task=attack (the main job): `python -m advrl.run +experiment=straight`.

1. the scenario for (kind, seed, T), found by code and cached, with its off-road target; Phi
   must come into view during the benign window, beside the road;
2. the patch optimised by Alg. 1 (`attack.mode=closed_loop`) or the unrolled model
   (`attack.mode=imagination`), resumable from the run directory; the patch returned is judged
   with it drawn into the world (`attack.select`);
3. that patch evaluated in the real simulator: physically (the patch on the ground, drawn by
   `eval.renderer`, gymnasium's own by default: `runs`, what success is judged by), through the
   attack's composite on the fast renderer's frames (`runs_composite`), and its margin.

Outputs in the run directory: metrics.json, patch.npy, patch.png (with its colorbar),
patch_print.png (the gray levels to print), trajectories.png/.npz, frames.png, attack.gif,
attack_state.pt (resume), tb/ (TensorBoard).
"""

from __future__ import annotations

from pathlib import Path

from advrl.attack.optimise import AttackState, optimise_patch
from advrl.attack.report import attack_metrics, evaluate_patch, print_summary, write_outputs
from advrl.attack.scenario import InfeasibleScenario
from advrl.attack.setup import build_attack, input_digests
from advrl.attack.state import NOT_THE_OPTIMISATION, STATE_FILE, load_state, save_state
from advrl.config.schema import Config, ConfigError
from advrl.eval.patch_eval import world_judge
from advrl.eval.rollout import rollout_window
from advrl.eval.sweep import NO_SCENARIO, REQUIRED_KEYS, write_no_scenario
from advrl.eval.tensorboard import attack_writer, iteration_logger
from advrl.io.digest import config_digest, job_digest

RESULT = ("metrics.json", REQUIRED_KEYS)  # what the table scripts read (advrl/eval/sweep.py)
__all__ = ["RESULT", "input_digests", "run"]


def run(cfg: Config, run_dir: Path) -> dict:
    (run_dir / NO_SCENARIO).unlink(missing_ok=True)
    a = cfg.attack
    try:
        setup = build_attack(cfg)
    except InfeasibleScenario as e:  # recorded: a sweep's aggregate tells such a track from a failed job
        write_no_scenario(run_dir, cfg, str(e))
        raise ConfigError(str(e)) from None
    scn, tgt = setup.scenario, setup.target
    # what the result depends on: the config and these files (metrics.json and finished.json hold both)
    inputs = input_digests(cfg, setup.cache)
    digest = job_digest(config_digest(cfg.as_dict()), inputs)
    state_digest = job_digest(config_digest(cfg.as_dict(), leave_out=NOT_THE_OPTIMISATION), inputs)

    # 1. the benign window: Phi in view, beside the road
    window = setup.window()
    setup.check_placement(window, rollout_window(window, setup.policy, scn.T).poses)
    world_window = setup.window(cfg.eval.renderer)  # the world the patch is judged in

    # 2. Alg. 1, resumable; the patch returned is the best judged in the world (attack.select)
    # Phi as the scenario has it (float64): the renderer's vertex truncation sees its last digits
    plan = setup.plan(world_judge(world_window, setup.policy, scn.T, scn.phi, a.objective, setup.target_path,
                                  tgt.pose, cfg.eval.success_radius, setup.target_frame, setup.world))
    state_path = run_dir / STATE_FILE
    state = load_state(state_path, state_digest, plan.schedule, setup.device) if a.resume else None
    if state is None:
        p0 = setup.initial_patch()
        state = AttackState(iteration=0, patch=p0, best_patch=p0.clone(), best_loss=float("inf"), best_iteration=-1)
    start = state.iteration
    writer = attack_writer(cfg.logger, run_dir)
    state, seconds = optimise_patch(setup.problem(window), a.mode, a.iterations, plan.lr, state,
                                    iteration_logger(writer, a.log_every),
                                    save=lambda st: save_state(state_path, st, state_digest, plan.schedule),
                                    save_every=a.save_every, backtracking=plan.backtracking, restarts=plan.restarts,
                                    selection=plan.selection)
    best, best_iteration = state.returned_patch()

    # 3. the returned patch in the real simulator: physically (judged), through the composite, margin
    evaluation = evaluate_patch(setup, window, world_window, best)
    done = state.iteration - start
    timing = {"attack_s": seconds, "iterations_run": done, "iterations_per_s": done / seconds if seconds > 0 else None}
    metrics = attack_metrics(setup, plan, state, evaluation, best_iteration, inputs, digest, timing)
    write_outputs(run_dir, setup, best, evaluation, metrics, writer, state.iteration)
    print_summary(metrics, run_dir)
    return metrics
