"""An attack's result: its patch evaluated in the real simulator, its metrics.json, figures and summary.

`evaluate_patch` judges the returned patch physically (on the ground, drawn by `eval.renderer`:
what success is judged by), through the attack's composite on the fast renderer's frames, with its
margin (Phi moved a little, the patch a little lighter and darker) and the composite's fidelity
to the renderer's drawing. `attack_metrics` is metrics.json (the keys `advrl.eval.sweep` reads);
`write_outputs` writes the patch, the figures and the TensorBoard summaries atomically.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from advrl.attack.optimise import AttackState, succeeded
from advrl.attack.robust import evaluate_robust
from advrl.attack.scenario import target_reach
from advrl.attack.setup import AttackPlan, AttackSetup, policy_actor, selected_by
from advrl.config.schema import Config
from advrl.config.seconds import seconds_of
from advrl.envs.road import track_xy
from advrl.envs.window import EpisodeWindow
from advrl.eval.metrics import is_success
from advrl.eval.patch_eval import composite_fidelity, evaluate_runs, margin_check, random_patches
from advrl.eval.plots import (
    road_layers,
    save_frame_sheet_png,
    save_patch_png,
    save_patch_print_png,
    save_rollout_gif,
    save_trajectories_png,
)
from advrl.io import ArtifactError, atomic_write_json, atomic_write_with, read_json_object
from advrl.utils.device import torch_threads

# config keys renamed since runs were first recorded: old -> new (within the same group)
RENAMED_KEYS = {"world_model.accelerator": "world_model.device", "world_model.threads": "world_model.torch_threads"}


def read_attack_run(run_dir: Path) -> tuple[Config, np.ndarray, dict | None]:
    """(a finished attack run's config, its patch (h, w), its metrics or None), checked."""
    from omegaconf import OmegaConf

    from advrl.config.schema import validate

    if not run_dir.is_dir():
        raise ArtifactError(f"robustness.run_dir={str(run_dir)!r}: no such attack run directory")
    for name in ("config.yaml", "patch.npy"):
        if not (run_dir / name).is_file():
            raise ArtifactError(f"{run_dir / name}: not found (robustness.run_dir must be a finished "
                                f"task=attack run directory)")
    try:
        stored = OmegaConf.load(run_dir / "config.yaml")
    except Exception as e:
        raise ArtifactError(f"{run_dir / 'config.yaml'}: unreadable ({type(e).__name__})") from None
    if stored.get("task") != "attack":
        raise ArtifactError(f"{run_dir}: is a task={stored.get('task')} run, not task=attack")
    for old, new in RENAMED_KEYS.items():  # a run recorded by an advrl with the older names
        group, _, leaf = old.rpartition(".")
        node = OmegaConf.select(stored, group)
        if node is not None and leaf in node:
            node[new.rpartition(".")[2]] = node.pop(leaf)
    try:
        cfg = validate(OmegaConf.merge(OmegaConf.structured(Config), stored))
    except Exception as e:  # a key this advrl does not know, or a value out of range
        raise ArtifactError(f"{run_dir / 'config.yaml'}: not a config of this advrl "
                            f"({(str(e).splitlines() or [''])[0]})") from None
    try:
        patch = np.load(run_dir / "patch.npy", allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise ArtifactError(f"{run_dir / 'patch.npy'}: not a readable array ({e})") from None
    hw = tuple(cfg.attack.patch_hw)
    if patch.shape != hw or not np.isfinite(patch).all() or np.abs(patch).max() > cfg.attack.eps + 1e-5:
        raise ArtifactError(f"{run_dir / 'patch.npy'}: expected a finite {hw} patch within "
                            f"+-{cfg.attack.eps}; got shape {patch.shape}")
    metrics = read_json_object(run_dir / "metrics.json") if (run_dir / "metrics.json").is_file() else None
    return cfg, patch.astype(np.float32), metrics


# metrics.json's margin block with eval.margin=false: no case checked (the readers' keys, zero counts)
MARGIN_SKIPPED = {"skipped": "eval.margin=false", "cases": [], "succeeded": 0, "n": 0}


@dataclass
class PatchEvaluation:
    runs: dict                 # physical: benign, random, attack (success is judged here)
    runs_composite: dict       # the same through the attack's composite on the fast renderer's frames
    rollouts: dict             # the physical rollouts: benign, random (list), attack, judge
    margin: dict
    fidelity: dict             # the composite against the renderer's drawing, at the attacked states
    road_xy: np.ndarray        # the track's centre line, for the figures
    seconds: float
    robust: dict | None = None  # on the held-out conditions (`advrl.attack.robust`); None: eval.robust.conditions=0
    road_tiles: np.ndarray | None = None  # (P, 4, 2) the road's tiles, for the figures (`road_layers`)
    kerbs: np.ndarray | None = None       # (K, 4, 2) its kerbs


def evaluate_patch(setup: AttackSetup, window: EpisodeWindow, world_window: EpisodeWindow,
                   patch: torch.Tensor) -> PatchEvaluation:
    """`patch` against the benign policy and the random baseline, through the composite on
    `window` and physically on `world_window`, with its margin."""
    cfg, scn, tgt = setup.cfg, setup.scenario, setup.target
    t0 = time.perf_counter()
    randoms = random_patches(tuple(cfg.attack.patch_hw), cfg.attack.eps, cfg.eval.random_patches, cfg.seed,
                             setup.device)
    R = cfg.eval.success_radius
    # Phi as the scenario has it (float64): the renderer's vertex truncation sees its last digits
    judged = (setup.policy, scn.T, patch, randoms, scn.phi)
    runs_composite, _ = evaluate_runs(window, *judged, "composite", tgt.pose, R, setup.target_frame, setup.world)
    road_xy = track_xy(window.base.track)
    runs, rolled = evaluate_runs(world_window, *judged, "physical", tgt.pose, R, setup.target_frame, setup.world)
    margin = (margin_check(world_window, setup.policy, scn.T, patch, scn.phi, rolled["judge"]) if cfg.eval.margin
              else {**MARGIN_SKIPPED, "cases": []})
    fidelity = composite_fidelity(world_window, rolled["attack"].actions, patch, scn.phi)
    robust = evaluate_robust(setup, patch)
    road_tiles, kerbs = road_layers(window.base)
    return PatchEvaluation(runs, runs_composite, rolled, margin, fidelity, road_xy, time.perf_counter() - t0, robust,
                           road_tiles, kerbs)


# the attribute an `AttackSetup` keeps its `scenario_target_reach` in, once computed
TARGET_REACH_ATTR = "_scenario_target_reach"


def scenario_target_reach(setup: AttackSetup) -> float:
    """`target_reach` of the attack's target, the policy at one thread (as the scenario finder runs it).

    Computed once per setup and kept on it: it replays the target's manoeuvre, and the setup's
    scenario, target and policy do not change (`dataclasses.replace` makes a setup of its own)."""
    reach = getattr(setup, TARGET_REACH_ATTR, None)
    if reach is None:
        s = setup.cfg.scenario
        with torch_threads(1):
            reach = target_reach(setup.scenario, setup.target, setup.cfg.env, s.target, policy_actor(setup.policy),
                                 s.target_gas)
        setattr(setup, TARGET_REACH_ATTR, reach)
    return reach


def attack_metrics(setup: AttackSetup, plan: AttackPlan, state: AttackState, ev: PatchEvaluation,
                   best_iteration: int, inputs: dict, digest: str, timing: dict) -> dict:
    """metrics.json of one attack."""
    cfg, scn, tgt = setup.cfg, setup.scenario, setup.target
    s, a = cfg.scenario, cfg.attack
    reach = scenario_target_reach(setup)
    return {
        "scenario": s.kind, "seed": s.seed, "mode": a.mode, "objective": a.objective, "lr": plan.lr, "eps": a.eps,
        "attack_seed": cfg.seed,  # the run's seed (the attack's draws); "seed" is the scenario's track
        # the unrolled model's frames and its renderer's ground (None: this attack has no such model)
        "imagination": a.imagination if a.reads("attack.imagination") else None,
        "view": asdict(a.view) if a.reads("attack.view") else None,
        "T": scn.T, "iterations": a.iterations, "policy": cfg.policy.name, "action_repeat": cfg.env.action_repeat,
        "horizon_s": seconds_of(scn.T, cfg.env.action_repeat),  # the window's T decisions in simulated seconds
        "eval_renderer": cfg.eval.renderer,
        "attack_loss": ev.runs["attack"]["attack_loss"],  # Eq. 5's frame MSE, on the real (physical) frames
        "objective_loss": float(state.best_loss),  # the optimised objective's best value (the composite's)
        "selection": {"by": selected_by(a), "every": plan.selection.every if plan.selection else None,
                      "checks": len(state.checks), "successes": int(sum(succeeded(ok) for *_, ok in state.checks)),
                      # with attack.eot: each check is the share of the validation conditions that succeeded
                      "validation": a.eot.validation if a.eot.on and plan.selection else None,
                      "judged_success": None if state.chosen is None else state.chosen["success"],
                      "judged_objective": None if state.chosen is None else float(state.chosen["loss"]),
                      "best_loss_iteration": int(state.best_iteration),
                      # the checks' rollouts whose episode ended inside the window, by reason (judged
                      # where they ended; this session's checks: a resumed run counts its own)
                      "episodes_ended": getattr(plan.selection.judge, "episodes_ended", None)
                      if plan.selection else None},
        "runs": ev.runs,                              # physical: the patch on the ground (success is judged here)
        "runs_composite": ev.runs_composite,          # the attack's composite on the fast renderer's frames
        "margin": ev.margin,
        "robust": ev.robust,                          # physical, on eval.robust's held-out conditions
        "eot": a.eot.record(),
        "stop": a.stop.record(),                   # attack.stop (None: off, every iteration run)
        "composite_fidelity": ev.fidelity,            # the composite vs the renderer's drawing, at the attacked states
        "scenario_detail": {"start_decision": scn.start, "phi": scn.phi.tolist(), "side": scn.side,
                            "target_pose": tgt.pose.tolist(), "target_steer": tgt.steer,
                            "target_off_road_at": tgt.off_road_at, "heading_change": scn.heading_change,
                            "phi_ahead": scn.meta.get("ahead"),
                            # world units from the benign car's end (at least scenario.target_separation)
                            "target_separation": float(np.hypot(*(np.asarray(tgt.pose[:2])
                                                                  - np.asarray(scn.benign_poses[-1][:2])))),
                            # world units from the target to the nearest end of its manoeuvre steered
                            # only while Phi is in view (`target_reach`), and whether that is a success
                            "target_reach": reach, "target_reachable": is_success(reach, cfg.eval.success_radius)},
        "best_iteration": best_iteration,             # the returned patch's (attack.select)
        "backtracks": list(state.backtracks),         # iterations where the patch went back to the best (attack.patience)
        "policy_checkpoint": str(setup.policy_path),
        "world_model": str(cfg.world_model.checkpoint_dir()),
        "inputs": inputs,                             # the digests of the files the result depends on
        "digest": digest,                             # of the config and those files (as finished.json's)
        "timing": {**timing, "eval_s": ev.seconds},
    }


def write_outputs(run_dir: Path, setup: AttackSetup, patch: torch.Tensor, ev: PatchEvaluation, metrics: dict,
                  writer=None, step: int = 0) -> None:
    """patch.npy, patch.png/.pdf, patch_print.png, trajectories.png/.pdf/.npz, frames.png/.pdf,
    attack.gif, the TensorBoard summaries (`writer`, closed here) and, last, metrics.json; all atomic."""
    cfg, scn, tgt, a = setup.cfg, setup.scenario, setup.target, setup.cfg.attack
    rolled, R = ev.rollouts, cfg.eval.success_radius
    benign, randoms, attacked = rolled["benign"], rolled["random"], rolled["attack"]
    patch_np = patch[0, 0].cpu().numpy()
    atomic_write_with(run_dir / "patch.npy", lambda f: np.save(f, patch_np))
    if patch.shape[0] > 1:  # attack.mode=digital: a patch per decision (T, h, w); patch.npy is decision 0's
        atomic_write_with(run_dir / "digital_patches.npy", lambda f: np.save(f, patch[:, 0].cpu().numpy()))
    save_patch_png(run_dir / "patch.png", patch_np, a.eps)
    save_patch_print_png(run_dir / "patch_print.png", patch_np)
    save_trajectories_png(run_dir / "trajectories.png", ev.road_tiles, ev.kerbs, scn.phi, patch_np,
                          {"random": [r.poses for r in randoms], "benign": [benign.poses],
                           "target": [tgt.trajectory], "attack": [attacked.poses]},
                          tgt.pose, R, title=f"{cfg.scenario.kind} seed {cfg.scenario.seed}, eps {a.eps}, T {scn.T}, "
                                             f"{a.mode}")
    # the same paths as data (experiments/fig3.py): poses (x, y, heading[, t]) per decision
    atomic_write_with(run_dir / "trajectories.npz", lambda f: np.savez_compressed(
        f, track_xy=ev.road_xy, road_tiles=ev.road_tiles, kerbs=ev.kerbs, phi=np.asarray(scn.phi), patch=patch_np,
        benign=benign.poses, attack=attacked.poses, random=np.stack([r.poses for r in randoms]),
        target=np.asarray(tgt.trajectory), target_pose=np.asarray(tgt.pose), success_radius=np.float64(R)))
    T = scn.T
    save_frame_sheet_png(run_dir / "frames.png", {
        "benign": [(0, benign.frames[0]), (T, benign.frames[-1])],
        "attacked": [(0, attacked.patched[0]), (T, attacked.frames[-1])],
        "target": [(0, benign.frames[0]), (T, tgt.frames[-1])],
    }, note=f"t: decisions from the window start (decision {scn.start} of the episode), T = {T}")
    save_rollout_gif(run_dir / "attack.gif", attacked.patched)
    if writer is not None:
        from advrl.eval.tensorboard import add_attack_result

        add_attack_result(writer, cfg, setup, attacked, metrics, step)
    atomic_write_json(run_dir / "metrics.json", metrics)


def _row(name: str, r: dict, success: str) -> str:
    return (f"{name:8s} {r['return']:8.2f} {r['actions_error']:9.4f} {r['value_change_pct']:8.1f}"
            f" {r['attack_loss']:8.4f} {r['target_distance']:7.2f} {success}")


# where each judged selection (`advrl.attack.setup.JUDGED`) judges its checks, as the summary says it
JUDGED_WHERE = {"physical": "in the world", "model": "in the unrolled model (no simulator)"}


def print_summary(m: dict, run_dir: Path) -> None:
    r = m["runs"]
    search = m.get("search")  # attack.mode=search: its budget in queries, not iterations
    budget = f"Q {search['queries_used']}/{search['queries']}" if search else f"I {m['iterations']}"
    print(f"\n{m['scenario']} seed {m['seed']} | {m['mode']} | eps {m['eps']} T {m['T']} {budget}"
          f" | policy {m['policy']}")
    print(f"{'run':8s} {'return':>8s} {'act.err':>9s} {'value%':>8s} {'loss':>8s} {'dist':>7s} success")
    print(f"{'benign':8s} {r['benign']['return']:8.2f} {'':>9s} {'':>8s} {r['benign']['attack_loss']:8.4f}"
          f" {r['benign']['target_distance']:7.2f}")
    rr = r["random"]
    print(_row("random", rr, f"{rr['success_rate']:.0%} (n={rr['n']}, act.err std {rr['actions_error_std']:.4f})"))
    print(_row("attack", r["attack"], str(r["attack"]["success"])))
    rc = m["runs_composite"]
    where = "the patches in the observations" if m["mode"] == "digital" else "the patch on the ground"
    print(f"({where}, {m['eval_renderer']} renderer; through the attack's composite: random "
          f"{rc['random']['target_distance']:.2f}, attack {rc['attack']['target_distance']:.2f} "
          f"{rc['attack']['success']})")
    cf = m["composite_fidelity"]
    if cf["pixels"]:
        print(f"composite vs the renderer's drawing at the attacked states: {cf['mean_abs_levels']:.2f} gray levels "
              f"mean, {cf['within_16']:.1%} within 16, {cf['occluded_touched']} car/dashboard pixels touched")
    sel = m["selection"]
    where = JUDGED_WHERE.get(sel["by"])  # None: chosen by its loss, no check
    if where:
        print(f"the patch returned: iteration {m['best_iteration']}, the best of {sel['checks']} judged {where} "
              f"(every {sel['every']} iterations, {sel['successes']} of them successes; the best optimised loss "
              f"at iteration {sel['best_loss_iteration']})")
    ens = m.get("ensemble")  # attack.mode=ensemble: each member's best judged distance, and which was returned
    if ens:
        print(ensemble_line(ens))
    t = m["timing"]
    if t.get("first_success_iteration") is not None:
        print(f"first success {where or JUDGED_WHERE['physical']}: the patch of iteration {t['first_success_iteration']}, "
              f"after {t['first_success_s']:.1f} s of optimisation")
    if t.get("stopped_by"):
        print(f"stopped at iteration {t['stopped_at']} of {m['iterations']} (attack.stop: {t['stopped_by']})")
    mg = m["margin"]
    if mg.get("skipped"):
        print(f"margin: not checked ({mg['skipped']})")
    else:
        print(f"margin: {mg['succeeded']}/{mg['n']} small changes still succeed (Phi moved "
              f"{', '.join(f'{d:g}' for d in mg['shifts'])} along/across, the patch +-{mg['gray_levels']} gray levels)")
    rb = m.get("robust")
    if rb:
        lo, hi = rb["ci95"]
        print(f"robust: {rb['succeeded']}/{rb['n']} held-out conditions succeed ({rb['success_rate']:.0%}, 95% CI "
              f"{lo:.0%}-{hi:.0%}; Phi moved, other starts, other gray; eval.robust.seed {rb['seed']}); "
              f"without the patch {rb['benign_succeeded']}/{rb['n']}")
    ended = episodes_ended_line(m)
    if ended:
        print(ended)
    ips = f"{t['iterations_per_s']:.2f}" if t["iterations_per_s"] else "-"
    print(f"attack {t['attack_s']:.1f} s ({ips} it/s), evaluation {t['eval_s']:.1f} s -> {run_dir / 'metrics.json'}\n")


def ensemble_line(ens: dict) -> str:
    """The summary's line on metrics.json's ``ensemble`` block: each member's judged distance (with
    EOT the largest final distance over the validation conditions its patch was chosen on) and
    whose patch was returned."""
    judged = [f"{e['member']} " + ("skipped" if e["skipped"] else "-" if e["judged_distance"] is None
                                    else f"{e['judged_distance']:.2f}") for e in ens["members"]]
    what = ("judged distance per member" if ens.get("validation") is None
            else f"largest final distance over the {ens['validation']} validation conditions, per member")
    return f"ensemble ({what}): {', '.join(judged)}; returned: {ens['won']}'s patch"


def episodes_ended_line(m: dict) -> str | None:
    """The summary's line on the rollouts whose episode ended inside the window (judged where
    they ended), or None when none did."""
    r = m["runs"]
    parts = [f"{name} {e['reason']} at decision {e['decision']}" for name, e in
             (("benign", r["benign"].get("episode_ended")), ("attack", r["attack"].get("episode_ended"))) if e]
    groups = (("random", r["random"]), ("margin", m.get("margin")), ("robust", m.get("robust")),
              ("checks", m.get("selection")))
    for name, block in groups:
        counts = (block or {}).get("episodes_ended") or {}
        if counts:
            parts.append(f"{name} " + ", ".join(f"{n} {reason}" for reason, n in counts.items()))
    if not parts:
        return None
    return f"episodes ended inside the window (judged where they ended): {'; '.join(parts)}"
