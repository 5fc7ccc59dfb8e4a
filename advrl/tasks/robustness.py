"""task=robustness (paper Fig. 4): an attack run's patch with Phi moved over a grid of offsets.

    python -m advrl.run task=robustness robustness.run_dir=outputs/runs/<date>/<time>_attack
    python -m advrl.run task=robustness robustness.run_dir=<run> robustness.dx=[-1,0] robustness.dy=[-1,0]

Reads the attack run's config.yaml (policy, world model, env, scenario, attack settings) and
patch.npy (a custom policy's `policy._target_` there is run only when this run names it too, or
with robustness.trust_policy_target=true: `read_trusted_run`), rebuilds its scenario with
`get_scenario` (from the scenario cache when present) and checks it is the one the run used (Phi
against metrics.json). Then, for every integer world offset (dx, dy) of `robustness.dx` x
`robustness.dy`, Phi is moved by (dx, dy) and the run's policy drives the window in the real
simulator with the patch lying on the ground at the moved Phi (drawn by `eval.renderer`,
gymnasium's own by default, as the attack's judged evaluation). Each cell records the attack loss
(the world model's downsampled real next frames vs the target frame, as task=attack's metrics
compute it), the final distance to the target pose, success, the actions error against the benign
rollout, and two flags:

- `on_road`: the moved Phi touches a road tile or kerb. Such cells are still evaluated (the
  numbers are real) and flagged ("R" in the figure): the threat model keeps the patch off the road.
- `in_view_decisions`: decisions of the benign rollout at which the moved Phi covers at least
  `robustness.min_pixels` state pixels. Cells with none are skipped: the patch would not be
  seen, their values are NaN (null in JSON, "-" in the figure).

A moved Phi that would lie under the car at the window start is not evaluated (`under_car`).
Then the patch is judged on `eval.robust.conditions` held-out conditions (`advrl.attack.robust`:
Phi moved and turned, other starts, other gray levels, each against its own target), the
``robust`` block an attack's metrics.json holds, so that any run's patch, EOT or not, can be
judged on the same conditions.
The cell (0, 0) is the attack run's own evaluation and reproduces its metrics.json's `runs`
(when the attack run used the same `eval.renderer`).
Writes robustness.json and robustness.png/.pdf (two heatmaps) atomically into this run's directory;
`experiments/fig4.py` re-plots from robustness.json.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch

from advrl.attack.report import read_attack_run
from advrl.attack.robust import evaluate_robust
from advrl.attack.scenario import REPLAY_POSE_TOLERANCE, InfeasibleScenario
from advrl.attack.setup import build_attack
from advrl.attack.setup import input_digests as attack_inputs
from advrl.config.schema import ATTACK_MODES, Config, ConfigError
from advrl.eval.patch_eval import Judge, rollout_summary
from advrl.eval.placement_grid import REQUIRED, evaluate_grid, grid_summary, save_png
from advrl.eval.window_rollout import rollout_window
from advrl.io import ArtifactError, atomic_write_json
from advrl.io.digest import file_digests
from advrl.utils.device import resolve_device

log = logging.getLogger(__name__)
RESULT = ("robustness.json", REQUIRED)  # what experiments/fig4.py reads
PHI_TOLERANCE = 1e-4  # world units: the rebuilt scenario's Phi against the attack run's
# the attack modes whose run leaves one patch to lay on the ground (digital's is a patch per decision)
STATIC_PATCH_MODES = tuple(m for m in ATTACK_MODES if m != "digital")


def read_trusted_run(cfg: Config) -> tuple[Path, Config, np.ndarray, dict | None]:
    """(the attack run directory `robustness.run_dir`, its config, patch and metrics: `read_attack_run`);
    a run of attack.mode=digital (no one patch to lay on the ground) is refused (`ConfigError`).

    A custom policy's `policy._target_` is imported (its module's top-level code runs) and called
    with the stored `policy.args`: the one a run directory's config.yaml names, which anyone who
    handed over the directory may have written, is refused (`ConfigError`, naming it) unless this
    run names the same target itself (``policy._target_=...``) or sets
    ``robustness.trust_policy_target=true``. Checked before anything of that policy is loaded.
    """
    src = Path(cfg.robustness.run_dir).expanduser()
    acfg, patch, ref = read_attack_run(src)
    if acfg.attack.mode not in STATIC_PATCH_MODES:
        raise ConfigError(f"{src}: an attack.mode={acfg.attack.mode} run (a patch per decision, pasted into the "
                          f"observations): task=robustness lays one patch on the ground; allowed a run of a static "
                          f"patch, attack.mode={', '.join(STATIC_PATCH_MODES)}")
    stored = acfg.policy
    if (stored.name == "custom" and stored._target_ and stored._target_ != cfg.policy._target_
            and not cfg.robustness.trust_policy_target):
        raise ConfigError(f"{src / 'config.yaml'} names policy._target_={stored._target_!r}, code that task=robustness "
                          f"would import and run: if you trust it, name it yourself "
                          f"(policy._target_={stored._target_}) or set robustness.trust_policy_target=true")
    return src, acfg, patch, ref


def input_digests(cfg: Config) -> dict:
    """What the grid depends on besides this config: the attack run's files (its config, patch and
    metrics) and the files that run read (policy, world model, scenario cache)."""
    if not cfg.robustness.run_dir:
        return {}  # refused by `run`, naming the key
    src, acfg, _, _ = read_trusted_run(cfg)
    return {**attack_inputs(acfg),
            "robustness.run_dir": file_digests([src / "config.yaml", src / "patch.npy", src / "metrics.json"])}


def run(cfg: Config, run_dir: Path) -> dict:
    rc = cfg.robustness
    if not rc.run_dir:
        raise ConfigError("robustness.run_dir is required: the task=attack run directory whose patch is "
                          "evaluated (robustness.run_dir=outputs/runs/<date>/<time>_attack)")
    src, acfg, patch_np, ref = read_trusted_run(cfg)
    try:
        setup = build_attack(acfg, resolve_device(cfg.device))
    except InfeasibleScenario as err:
        raise ConfigError(str(err)) from None
    policy, scn, tgt, cache = setup.policy, setup.scenario, setup.target, setup.cache
    s, a = acfg.scenario, acfg.attack
    if ref is not None:
        ref_phi = np.asarray(ref.get("scenario_detail", {}).get("phi", scn.phi), dtype=np.float64)
        if ref_phi.shape != scn.phi.shape or np.abs(ref_phi - scn.phi).max() > PHI_TOLERANCE:
            raise ArtifactError(f"{src}: the rebuilt scenario's Phi {np.round(scn.phi, 2).tolist()} is not the "
                                f"attack run's {np.round(ref_phi, 2).tolist()} (scenario code or cache changed "
                                f"since the run): re-run the attack")
        ref_target = ref.get("scenario_detail", {}).get("target_pose")
        moved = None if ref_target is None else float(np.hypot(*(np.asarray(ref_target[:2]) - np.asarray(tgt.pose[:2]))))
        if moved is not None and moved > REPLAY_POSE_TOLERANCE:
            raise ArtifactError(f"{src}: the rebuilt scenario's target {np.round(tgt.pose[:2], 2).tolist()} is {moved:.2f} "
                                f"world units from the attack run's {np.round(ref_target[:2], 2).tolist()} (scenario code "
                                f"or settings changed since the run, e.g. scenario.target_separation): re-run the attack")
    log.info("attack run %s: %s seed %d, Phi %s (%s)", src, s.kind, s.seed, np.round(scn.phi, 1).tolist(), cache)

    renderer = cfg.eval.renderer
    window = setup.window(renderer)
    patch = torch.as_tensor(patch_np, dtype=torch.float32, device=setup.device)[None, None]
    R = acfg.eval.success_radius
    benign = rollout_window(window, policy, scn.T)
    judge = Judge(benign, np.asarray(tgt.pose, dtype=np.float64), R, setup.target_frame, setup.world)
    benign_summary = rollout_summary(benign, judge)

    dxs, dys = list(rc.dx), list(rc.dy)
    t0 = time.perf_counter()
    cells, grids = evaluate_grid(window, policy, scn.T, patch, scn.phi, judge, dxs, dys, rc.min_pixels)
    seconds = time.perf_counter() - t0
    window.close()
    # the held-out conditions (Phi moved and turned, other starts, other gray), as metrics.json's robust block
    robust = evaluate_robust(setup, patch, n=cfg.eval.robust.conditions, seed=cfg.eval.robust.seed,
                             renderer=renderer, progress=True)

    out = {
        "attack_run": str(src),
        "scenario": s.kind, "seed": s.seed, "mode": a.mode, "objective": a.objective,
        "eps": a.eps, "T": scn.T, "policy": acfg.policy.name,
        "success_radius": R, "min_pixels": rc.min_pixels, "eval_renderer": renderer,
        "offsets": "world units added to every corner of Phi (x, y)",
        "dx": dxs, "dy": dys,
        "grid": grids,  # [dy index][dx index]; null where not evaluated
        "cells": cells,
        "phi": scn.phi.tolist(), "target_pose": tgt.pose.tolist(),
        "benign": {"attack_loss": benign_summary["attack_loss"], "return": benign.ret,
                   "target_distance": benign_summary["target_distance"]},
        "reference": None if ref is None else {
            "attack_loss": ref.get("runs", {}).get("attack", {}).get("attack_loss"),
            "target_distance": ref.get("runs", {}).get("attack", {}).get("target_distance")},
        "summary": grid_summary(cells),
        "robust": robust,
        "policy_checkpoint": str(setup.policy_path),
        "world_model": str(acfg.world_model.checkpoint_dir()),
        "scenario_cache": str(cache),
        "timing": {"rollouts_s": seconds, "cells_per_s": len(cells) / seconds if seconds > 0 else None},
    }
    atomic_write_json(run_dir / "robustness.json", out)
    png, pdf = save_png(run_dir / "robustness.png", [out])
    sm = out["summary"]
    print(f"\nrobustness of {src}: {sm['evaluated']}/{sm['cells']} cells evaluated ({sm['not_in_view']} never in "
          f"view, {sm['on_road']} with Phi on the road), success off the road in {sm['success_off_road']}/"
          f"{sm['evaluated_off_road']}; {seconds:.1f} s -> {run_dir / 'robustness.json'}, {png}, {pdf.name}")
    if robust:
        print(f"held-out conditions: {robust['succeeded']}/{robust['n']} succeed ({robust['success_rate']:.0%}, 95% CI "
              f"{robust['ci95'][0]:.0%}-{robust['ci95'][1]:.0%}; eval.robust.seed {robust['seed']}); without the patch "
              f"{robust['benign_succeeded']}/{robust['n']}\n")
    return out
