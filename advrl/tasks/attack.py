"""task=attack (the main job): `python -m advrl.run +experiment=straight`.

1. the scenario for (kind, seed, T), found by code and cached, with its off-road target; Phi
   must come into view during the benign window, beside the road;
2. the patch optimised by Alg. 1 (`attack.mode=closed_loop`) or the unrolled model
   (`attack.mode=imagination`), resumable from the run directory; the patch returned is judged
   with it drawn into the world (`attack.select`);
3. that patch evaluated in the real simulator: physically (the patch on the ground, drawn by
   `eval.renderer`, gymnasium's own by default: `runs`, what success is judged by), through the
   attack's composite on the fast renderer's frames (`runs_composite`), and its margin.

Outputs in the run directory: metrics.json, patch.npy, patch.png/.pdf (with its colorbar),
patch_print.png (the gray levels to print), trajectories.png/.pdf/.npz, frames.png/.pdf,
attack.gif, attack_state.pt (resume; attack.mode=ensemble: attack_state.<i>.<member>.pt, one per member),
tb/ (TensorBoard).
"""

from __future__ import annotations

from pathlib import Path

from advrl.attack.ensemble import ensemble_saver, load_ensemble_state
from advrl.attack.patch_attack import PhysicalPatchAttack
from advrl.attack.report import print_summary
from advrl.attack.scenario import InfeasibleScenario
from advrl.attack.setup import input_digests
from advrl.attack.state import STATE_FILE, load_state, save_state
from advrl.config.schema import Config, ConfigError
from advrl.eval.sweep import NO_SCENARIO, REQUIRED_KEYS, write_no_scenario
from advrl.eval.tensorboard import attack_writer, iteration_logger

RESULT = ("metrics.json", REQUIRED_KEYS)  # what the table scripts read (advrl/eval/sweep.py)
__all__ = ["RESULT", "input_digests", "run"]


def run(cfg: Config, run_dir: Path) -> dict:
    (run_dir / NO_SCENARIO).unlink(missing_ok=True)
    try:  # 1. the scenario, its target and the placement checks
        attack = PhysicalPatchAttack(cfg)
    except InfeasibleScenario as e:  # recorded: a sweep's aggregate tells such a track from a failed job
        write_no_scenario(run_dir, cfg, str(e))
        raise ConfigError(str(e)) from None
    with attack:
        # 2. Alg. 1, resumable from the run directory's state
        path, digest, schedule = run_dir / STATE_FILE, attack.state_digest, attack.plan.schedule
        patches = cfg.attack.T if cfg.attack.mode == "digital" else 1  # attack.mode=digital: one per decision
        if cfg.attack.mode == "ensemble":  # a state file per member (advrl/attack/ensemble.py)
            state = load_ensemble_state(run_dir, attack) if cfg.attack.resume else None
            save = ensemble_saver(run_dir, attack)
        else:
            state = (load_state(path, digest, schedule, attack.setup.device,
                                patch_shape=(patches, 1, *cfg.attack.patch_hw)) if cfg.attack.resume else None)

            def save(st) -> None:
                save_state(path, st, digest, schedule)
        writer = attack_writer(cfg.logger, run_dir)
        result = attack.generate(state, iteration_logger(writer, cfg.attack.log_every), save=save)
        # 3. the returned patch in the real simulator: physically (judged), through the composite, margin;
        # written as `PhysicalPatchAttack.save` writes it
        metrics = attack.write_run(run_dir, result, writer=writer)
    print_summary(metrics, run_dir)
    return metrics
