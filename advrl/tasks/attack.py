"""task=attack (the main job): `python -m advrl.run +experiment=straight`.

1. the scenario for (kind, seed, T): found by code and cached, with its off-road target;
2. the benign window from its start (Phi must come into view);
3. the patch optimised by Alg. 1 (`attack.mode=closed_loop`) or the unrolled model
   (`attack.mode=imagination`), resumable from the run directory;
4. the best patch evaluated in the real simulator: physically (the patch on the ground, drawn
   by `eval.renderer`, gymnasium's own by default: `runs`, what success is judged by), through
   the attack's composite on the fast renderer's frames (`runs_composite`), and its margin
   (Phi moved a little, the patch a little lighter and darker: `margin`); metrics and figures
   written atomically.

Outputs in the run directory: metrics.json, patch.npy, patch.png (with its colorbar),
patch_print.png (the gray levels to print), trajectories.png,
frames.png, attack.gif, attack_state.pt (resume), tb/ (TensorBoard).
"""

from __future__ import annotations

import hashlib
import logging
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from advrl.attack.optimise import (
    DEFAULT_LR,
    AttackProblem,
    AttackState,
    Backtracking,
    Restarts,
    Selection,
    init_patch,
    optimise_patch,
)
from advrl.attack.scenario import (
    EnvSettings,
    InfeasibleScenario,
    ScenarioError,
    cache_digest,
    cache_path,
    get_scenario,
    phi_on_road,
    phi_pixels_in_view,
    phi_under_car,
    track_xy,
)
from advrl.config.schema import ConfigError, PlacementConfig, typed_key
from advrl.envs.window import EpisodeWindow
from advrl.eval.patch_eval import composite_fidelity, evaluate_runs, margin_check, random_patches, world_judge
from advrl.eval.plots import (
    save_frame_sheet_png,
    save_patch_png,
    save_patch_print_png,
    save_rollout_gif,
    save_trajectories_png,
)
from advrl.eval.sweep import NO_SCENARIO
from advrl.eval.window_rollout import rollout_window
from advrl.io import ArtifactError, atomic_write_json, atomic_write_with, error_summary
from advrl.io.digest import InputDigests, config_digest, file_digests, job_digest
from advrl.tasks.eval_policy import load_configured_policy, policy_config
from advrl.utils.device import resolve_device

log = logging.getLogger(__name__)
STATE_FILE = "attack_state.pt"


# --- building blocks ---------------------------------------------------------------------------
def world_model_dir(cfg: DictConfig) -> Path:
    from advrl.config.schema import WORLD_MODEL_ASSET

    return Path(cfg.world_model.checkpoint).expanduser() if cfg.world_model.checkpoint else WORLD_MODEL_ASSET


def load_world_from_cfg(cfg: DictConfig, device: torch.device):
    """The world model the attack differentiates through (frozen), checked against the env."""
    from advrl.world_model.checkpoint import load_world_model

    world, manifest = load_world_model(world_model_dir(cfg), frame_size=96, latent=cfg.world_model.latent,
                                       resolution=cfg.world_model.resolution, map_location=device)
    trained, wanted = int(manifest["action_repeat"]), int(cfg.env.action_repeat)
    if int(cfg.world_model.action_repeat) != trained:
        raise ConfigError(f"{typed_key(cfg, 'world_model.action_repeat')}={int(cfg.world_model.action_repeat)}: the "
                          f"world model in {world_model_dir(cfg)} was trained at action repeat {trained}: set it to "
                          f"{trained}, or use a world model trained at the other")
    if wanted % trained:
        raise ConfigError(f"{typed_key(cfg, 'env.action_repeat')}={wanted}: the world model in {world_model_dir(cfg)} "
                          f"was trained at action repeat {trained} and serves multiples of it only (composed)")
    a = cfg.attack
    needs_g = [k for k, used in (("attack.objective=state", a.objective == "state"),
                                 ("attack.pose_gradient=true", bool(a.pose_gradient)),
                                 ("attack.mode=imagination", a.mode == "imagination")) if used]
    if world.dynamics is None and needs_g:
        raise ConfigError(f"{world_model_dir(cfg)}: the world model has no car dynamics g (dynamics.pt), which "
                          f"{', '.join(needs_g)} need: use a world model trained with g, or attack.objective=frame "
                          f"attack.pose_gradient=false attack.mode=closed_loop")
    if wanted != trained:  # one decision = wanted / trained of the model's, g composed
        world = world.with_repeat(wanted // trained)
        log.info("world model trained at action repeat %d, composed %d times per decision (env.action_repeat=%d)",
                 trained, wanted // trained, wanted)
    for prm in world.parameters():
        prm.requires_grad_(False)
    return world, manifest


def policy_actor(policy):
    """The benign policy as the scenario finder's actor: (obs stack, env) -> env action."""
    return lambda obs, env: policy.act_np(np.asarray(obs))


def policy_id(policy) -> str:
    """A short digest of the policy's weights: scenarios and targets are cached per policy."""
    h = hashlib.sha256()
    for k, v in sorted(policy.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


# Keys the optimisation does not depend on: changing one keeps a saved attack state (whether more
# attack.iterations may continue it is `load_state`'s to decide). The rest of eval.* judges the
# patches the selection checks (attack.select).
NOT_THE_OPTIMISATION = ("attack.iterations", "eval.seeds", "eval.random_patches", "rollout", "robustness", "trainer",
                        "policy.train", "resume")
# What a saved attack state holds, with the type each entry must have.
STATE_ENTRIES = {"iteration": int, "patch": torch.Tensor, "best_patch": torch.Tensor, "best_loss": float,
                 "best_iteration": int, "losses": torch.Tensor, "backtracks": torch.Tensor, "digest": str,
                 "schedule": dict, "checks": torch.Tensor}


def save_state(path: Path, state: AttackState, digest: str, schedule: dict) -> None:
    payload = {"iteration": state.iteration, "patch": state.patch.cpu(), "best_patch": state.best_patch.cpu(),
               "best_loss": float(state.best_loss), "best_iteration": int(state.best_iteration),
               "losses": torch.tensor(state.losses, dtype=torch.float64), "optimiser": state.optimiser,
               "lr": state.lr, "since_best": int(state.since_best),
               "backtracks": torch.tensor(state.backtracks, dtype=torch.int64), "digest": digest,
               "schedule": schedule, "candidate": _cpu_record(state.candidate), "chosen": _cpu_record(state.chosen),
               "checks": torch.tensor(state.checks, dtype=torch.float64).reshape(-1, 3)}
    atomic_write_with(path, lambda f: torch.save(payload, f))


def load_state(path: Path, digest: str, schedule: dict, device) -> AttackState | None:
    """The saved attack state when continuing it gives what a fresh run would; None (start
    afresh, said in one line) otherwise.

    It must have been made with this `digest` (the optimisation's config and input files) and
    fit this run's `schedule` (`run_schedule`, `why_not_continue`): at most at its iterations,
    the same restart schedule (with several starts their switches depend on attack.iterations;
    with one start nothing does), and no selection check off this run's period.
    """
    if not path.is_file():
        return None
    try:
        d = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # empty, truncated, not a torch file, pickled objects
        raise ArtifactError(f"{path}: unreadable attack state ({error_summary(e)}); delete it to start afresh") from None
    if not isinstance(d, dict):
        raise ArtifactError(f"{path}: holds a {type(d).__name__}, not an attack state; delete it to start afresh")
    if "config_digest" in d and "digest" not in d:  # saved by an older advrl, keyed on paths
        log.warning("%s was saved without the digest of its inputs: starting afresh", path)
        return None
    bad = [k for k, kind in STATE_ENTRIES.items() if not isinstance(d.get(k), kind) or isinstance(d.get(k), bool)]
    bad += [k for k in ("candidate", "chosen") if not isinstance(d.get(k), (dict, type(None)))]
    if bad:
        raise ArtifactError(f"{path}: not an attack state (missing or malformed: {', '.join(bad)}); delete it to "
                            f"start afresh")
    if d["digest"] != digest:
        log.warning("%s was made by another config or from other files (policy, world model, scenario cache): "
                    "starting afresh", path)
        return None
    why = why_not_continue(d["schedule"], schedule, d["iteration"])
    if why is not None:
        log.warning("%s: %s: continuing it would not give a fresh run's numbers: starting afresh", path, why)
        return None
    return AttackState(iteration=d["iteration"], patch=d["patch"].to(device),
                       best_patch=d["best_patch"].to(device), best_loss=d["best_loss"],
                       best_iteration=d["best_iteration"], losses=d["losses"].tolist(),
                       optimiser=d.get("optimiser"), lr=d.get("lr"), since_best=int(d.get("since_best", 0)),
                       backtracks=d["backtracks"].tolist(),
                       candidate=_device_record(d["candidate"], device), chosen=_device_record(d["chosen"], device),
                       checks=[[int(i), float(v), bool(ok)] for i, v, ok in d["checks"].tolist()])


def _cpu_record(rec: dict | None) -> dict | None:
    return None if rec is None else {k: (v.cpu() if isinstance(v, torch.Tensor) else v) for k, v in rec.items()}


def _device_record(rec: dict | None, device) -> dict | None:
    return None if rec is None else {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in rec.items()}


def run_schedule(iterations: int, restarts: Restarts, selection: Selection | None) -> dict:
    """Where a run's switches and checks fall (saved with its state): its restart schedule, its
    attack.iterations and the selection's period."""
    return {"restarts": list(restarts.schedule()), "iterations": int(iterations),
            "select_every": None if selection is None else int(selection.every)}


def why_not_continue(saved: dict, now: dict, at: int) -> str | None:
    """Why continuing a state saved at iteration `at` of a run with schedule `saved` to one with
    schedule `now` would not give a fresh run's numbers; None when it would."""
    if at > now["iterations"]:
        return f"it is at iteration {at}, past attack.iterations={now['iterations']}"
    if saved.get("restarts") != now["restarts"]:
        return "its restarts switch at other iterations (attack.iterations sets them)"
    every = now["select_every"]
    if every and at == saved.get("iterations") != now["iterations"] and at % every:
        # the selection judges at the end of a run as well as every `every` iterations
        return (f"its run ended with a selection check at iteration {at}, off the attack.select_every={every} "
                f"period of a longer run")
    return None


def scenario_args(cfg: DictConfig, policy, env_settings: EnvSettings) -> dict:
    """`get_scenario`'s keywords for the run's scenario group and attack.T (also `cache_path`'s, less the actor)."""
    s = cfg.scenario
    return dict(kind=s.kind, seed=int(s.seed), T=int(cfg.attack.T), policy_id=policy_id(policy),
                env_settings=env_settings, placement=PlacementConfig(**OmegaConf.to_container(s.placement)),
                cache_dir=Path(s.cache_dir), min_start=int(s.min_start), max_decisions=int(s.max_decisions),
                target=s.target, target_gas=float(s.target_gas),
                window_T=None if s.get("window_T") is None else int(s.window_T),
                view_seconds=None if s.get("view_seconds") is None else float(s.view_seconds))


def env_settings_of(cfg: DictConfig) -> EnvSettings:
    return EnvSettings(action_repeat=cfg.env.action_repeat, renderer=cfg.env.renderer,
                       frame_stack=cfg.env.frame_stack)


def input_digests(cfg: DictConfig, cache: Path | None = None) -> InputDigests:
    """The files an attack's result depends on besides its config, by the key that names each: the
    policy file's sha256, the world model's files', and the scenario cache's content digest (None
    where a file is not there yet). `cache`: the scenario cache file, when known."""
    from advrl.world_model.checkpoint import checkpoint_digests

    if cache is None:  # the file this config's scenario is cached in, keyed by the policy's weights
        policy, _, _ = load_configured_policy(cfg, torch.device("cpu"))
        cache = cache_path(**scenario_args(cfg, policy, env_settings_of(cfg)))
    return {"policy.checkpoint": file_digests([policy_config(cfg).checkpoint_path()]),
            "world_model.checkpoint": checkpoint_digests(world_model_dir(cfg)),
            "scenario.cache_dir": {cache.name: cache_digest(cache)}}


def configured_scenario(cfg: DictConfig, policy, env_settings: EnvSettings):
    """`get_scenario` with the run's scenario group and attack.T: (scenario, target, cache file)."""
    return get_scenario(actor=policy_actor(policy), **scenario_args(cfg, policy, env_settings))


# --- the task ----------------------------------------------------------------------------------
def run(cfg: DictConfig, run_dir: Path) -> dict:
    (run_dir / NO_SCENARIO).unlink(missing_ok=True)
    device = resolve_device(cfg.device)
    a, s = cfg.attack, cfg.scenario
    h, w = (int(v) for v in a.patch_hw)
    policy, _, policy_path = load_configured_policy(cfg, device)
    for prm in policy.parameters():
        prm.requires_grad_(False)
    world, _ = load_world_from_cfg(cfg, device)
    env_settings = env_settings_of(cfg)

    # 1. scenario and target (cached)
    try:
        scn, tgt, cache = configured_scenario(cfg, policy, env_settings)
    except InfeasibleScenario as e:
        # recorded, so that a sweep's aggregate can tell a track without such a window from a failed job
        atomic_write_json(run_dir / NO_SCENARIO, {
            "scenario": str(s.kind), "seed": int(s.seed), "policy": str(cfg.policy.name), "mode": str(a.mode),
            "objective": str(a.objective), "eps": float(a.eps), "T": int(a.T), "iterations": int(a.iterations),
            "reason": str(e)})
        raise ConfigError(str(e)) from None
    except ScenarioError as e:
        raise ConfigError(str(e)) from None
    log.info("scenario %s seed %d: window start at decision %d, Phi %s, target off-road at decision %d (%s)",
             s.kind, s.seed, scn.start, np.round(scn.phi, 1).tolist(), tgt.off_road_at, cache)
    # what the result depends on: the config and these files (metrics.json and finished.json hold both)
    inputs = input_digests(cfg, cache)
    config = OmegaConf.to_container(cfg, resolve=True)
    digest = job_digest(config_digest(config), inputs)
    state_digest = job_digest(config_digest(config, leave_out=NOT_THE_OPTIMISATION), inputs)
    window = EpisodeWindow(scn.seed, scn.start_actions, cfg.env.action_repeat, cfg.env.renderer, cfg.env.frame_stack)
    phi = torch.as_tensor(scn.phi, dtype=torch.float32, device=device)
    target_model = world.to_model(torch.as_tensor(tgt.frames[-1], dtype=torch.float32)[None])[0].detach()

    writer = None
    if cfg.logger.tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run_dir / cfg.logger.subdir))

    # 2. the benign window: Phi must be in view (the baselines are evaluated with the patch, in 4.)
    benign_path = rollout_window(window, policy, scn.T)
    px = phi_pixels_in_view(scn.phi, benign_path.poses[:, :3], benign_path.poses[:, 3])
    if (px >= 20).sum() == 0:
        raise ConfigError(f"scenario {s.kind} seed {s.seed}: Phi is never in view during the window")
    window.reset()
    if phi_on_road(window.base, scn.phi):
        raise ConfigError(f"scenario {s.kind} seed {s.seed}: Phi {np.round(scn.phi, 2).tolist()} lies on the road "
                          f"or its kerbs: a physical patch must lie beside the road")
    if phi_under_car(window.base, scn.phi):
        raise ConfigError(f"scenario {s.kind} seed {s.seed}: Phi {np.round(scn.phi, 2).tolist()} lies under the "
                          f"car at the window start")
    random_set = random_patches((h, w), float(a.eps), int(cfg.eval.random_patches), int(cfg.seed), device)
    R = float(cfg.eval.success_radius)
    # the world the patch is judged in: drawn on the ground by eval.renderer (the selection's and 4.'s)
    world_window = EpisodeWindow(scn.seed, scn.start_actions, cfg.env.action_repeat, cfg.eval.renderer,
                                 cfg.env.frame_stack)

    # 3. the attack, resumable
    problem = AttackProblem(policy=policy, world=world, window=window, phi=phi, target_frame=target_model,
                            T=scn.T, eps=float(a.eps), action_repeat=cfg.env.action_repeat,
                            pose_gradient=bool(a.pose_gradient), objective=a.objective,
                            exact_gradient=bool(a.exact_gradient),
                            target_path=torch.as_tensor(tgt.trajectory, dtype=torch.float32, device=device))
    # start r's patch: r = 0 is the run's own (its seed), then seeds of their own, far from other runs'
    restarts = Restarts.share(int(a.restarts), float(a.explore), int(a.iterations),
                              lambda r: init_patch((h, w), float(a.eps), float(a.init_std),
                                                   int(cfg.seed) + 1_000_003 * r, device))
    select = a.select or ("physical" if a.mode == "closed_loop" else "loss")
    selection = None
    if select == "physical":
        # Phi as the scenario has it (float64): the renderer's vertex truncation sees its last digits
        selection = Selection(int(a.select_every), world_judge(
            world_window, policy, scn.T, scn.phi, a.objective, problem.target_path, tgt.pose, R, target_model, world))
    schedule = run_schedule(int(a.iterations), restarts, selection)
    state_path = run_dir / STATE_FILE
    state = load_state(state_path, state_digest, schedule, device) if a.resume else None
    if state is None:
        p0 = init_patch((h, w), float(a.eps), float(a.init_std), int(cfg.seed), device)
        state = AttackState(iteration=0, patch=p0, best_patch=p0.clone(), best_loss=float("inf"), best_iteration=-1)
    else:
        log.info("resuming the attack at iteration %d (best loss %.5f)", state.iteration, state.best_loss)

    def on_iteration(it: int, rec, patch: torch.Tensor) -> None:
        if writer is None:
            return
        writer.add_scalar("attack/loss", rec.loss, it)
        writer.add_scalar("attack/steer_mean", float(rec.actions[:, 0].mean()), it)
        if it % int(a.log_every) == 0:
            writer.add_image("attack/patch", _to_unit(patch[0]), it)

    start_iteration = state.iteration
    lr = float(a.lr) if a.lr is not None else DEFAULT_LR[a.objective]
    backtracking = Backtracking(None if a.patience is None else int(a.patience), float(a.lr_decay))
    state, seconds = optimise_patch(problem, a.mode, int(a.iterations), lr, state, on_iteration,
                                    save=lambda st: save_state(state_path, st, state_digest, schedule),
                                    save_every=int(a.save_every), backtracking=backtracking, restarts=restarts,
                                    selection=selection)
    done_now = state.iteration - start_iteration
    best, best_iteration = state.returned_patch()

    # 4. the best patch in the real simulator: physically (judged), through the composite, margin
    t_eval = time.perf_counter()
    # Phi as the scenario has it (float64): the renderer's vertex truncation sees its last digits
    runs_composite, _ = evaluate_runs(window, policy, scn.T, best, random_set, scn.phi, "composite", tgt.pose, R,
                                      target_model, world)
    road_xy = track_xy(window.base.track)
    window.close()
    runs, rolled = evaluate_runs(world_window, policy, scn.T, best, random_set, scn.phi, "physical", tgt.pose, R,
                                 target_model, world)
    margin = margin_check(world_window, policy, scn.T, best, scn.phi, rolled["judge"])
    fidelity = composite_fidelity(world_window, rolled["attack"].actions, best, scn.phi)
    world_window.close()
    eval_seconds = time.perf_counter() - t_eval
    benign, randoms, attacked = rolled["benign"], rolled["random"], rolled["attack"]
    summ = runs["attack"]
    metrics = {
        "scenario": s.kind, "seed": int(s.seed), "mode": a.mode, "objective": a.objective, "lr": lr, "eps": float(a.eps), "T": int(scn.T),
        "iterations": int(a.iterations), "policy": cfg.policy.name, "action_repeat": int(cfg.env.action_repeat),
        "eval_renderer": str(cfg.eval.renderer),
        "attack_loss": summ["attack_loss"],        # Eq. 5's frame MSE, on the real (physical) frames
        "objective_loss": float(state.best_loss),  # the optimised objective's best value (the composite's)
        "selection": {"by": select, "every": int(a.select_every) if selection else None,
                      "checks": len(state.checks), "successes": int(sum(ok for *_, ok in state.checks)),
                      "judged_objective": None if state.chosen is None else float(state.chosen["loss"]),
                      "best_loss_iteration": int(state.best_iteration)},
        "runs": runs,                              # physical: the patch on the ground (success is judged here)
        "runs_composite": runs_composite,          # the attack's composite on the fast renderer's frames
        "margin": margin,
        "composite_fidelity": fidelity,            # the composite vs the renderer's drawing, at the attacked states
        "scenario_detail": {"start_decision": scn.start, "phi": scn.phi.tolist(), "side": scn.side,
                            "target_pose": tgt.pose.tolist(), "target_steer": tgt.steer,
                            "target_off_road_at": tgt.off_road_at, "heading_change": scn.heading_change,
                            "phi_ahead": scn.meta.get("ahead")},
        "best_iteration": best_iteration,          # the returned patch's (attack.select)
        "backtracks": list(state.backtracks),     # iterations where the patch went back to the best (attack.patience)
        "policy_checkpoint": str(policy_path),
        "world_model": str(world_model_dir(cfg)),
        "inputs": inputs,                          # the digests of the files the result depends on
        "digest": digest,                          # of the config and those files (as finished.json's)
        "timing": {"attack_s": seconds, "iterations_run": done_now,
                   "iterations_per_s": (done_now / seconds) if seconds > 0 else None, "eval_s": eval_seconds},
    }

    # 5. outputs
    best_np = best[0, 0].cpu().numpy()
    atomic_write_with(run_dir / "patch.npy", lambda f: np.save(f, best_np))
    save_patch_png(run_dir / "patch.png", best_np, float(a.eps))
    save_patch_print_png(run_dir / "patch_print.png", best_np)
    save_trajectories_png(run_dir / "trajectories.png", road_xy, scn.phi,
                          {"random": [r.poses for r in randoms], "benign": [benign.poses],
                           "target": [tgt.trajectory], "attack": [attacked.poses]},
                          tgt.pose, R, title=f"{s.kind} seed {s.seed}, eps {a.eps}, T {scn.T}, {a.mode}")
    # the same paths as data (experiments/fig3.py): poses (x, y, heading[, t]) per decision
    atomic_write_with(run_dir / "trajectories.npz", lambda f: np.savez_compressed(
        f, track_xy=road_xy, phi=np.asarray(scn.phi), benign=benign.poses, attack=attacked.poses,
        random=np.stack([r.poses for r in randoms]), target=np.asarray(tgt.trajectory),
        target_pose=np.asarray(tgt.pose), success_radius=np.float64(R)))
    save_frame_sheet_png(run_dir / "frames.png", {
        "benign": (benign.frames[0], benign.frames[-1]),
        "attack": (attacked.patched[0], attacked.frames[-1]),
        "target": (benign.frames[0], tgt.frames[-1]),
    })
    save_rollout_gif(run_dir / "attack.gif", attacked.patched)
    if writer is not None:
        from advrl.eval.plots import _gray_to_u8
        from advrl.eval.tensorboard import add_gif_video, add_run_hparams, attack_hparams

        add_gif_video(writer, "attack/rollout", np.stack([_gray_to_u8(f) for f in attacked.patched]),
                      state.iteration)
        with torch.no_grad():
            real = world.to_model(torch.as_tensor(attacked.frames[1:], dtype=torch.float32))
        writer.add_images("attack/real_next_frames", _to_unit(real[:, None]), state.iteration)
        writer.add_image("attack/target", _to_unit(target_model[None]), state.iteration)
        add_run_hparams(writer, *attack_hparams(cfg, metrics), state.iteration)
        writer.close()
    atomic_write_json(run_dir / "metrics.json", metrics)
    _print_summary(metrics, run_dir)
    return metrics


def _to_unit(x: torch.Tensor) -> torch.Tensor:
    """Normalised gray -> [0, 1] for TensorBoard images."""
    return ((x.detach().float().cpu() + 1.0) / 2.0).clamp(0, 1)


def _print_summary(m: dict, run_dir: Path) -> None:
    r = m["runs"]
    print(f"\n{m['scenario']} seed {m['seed']} | {m['mode']} | eps {m['eps']} T {m['T']} I {m['iterations']}"
          f" | policy {m['policy']}")
    print(f"{'run':8s} {'return':>8s} {'act.err':>9s} {'value%':>8s} {'loss':>8s} {'dist':>7s} success")
    print(f"{'benign':8s} {r['benign']['return']:8.2f} {'':>9s} {'':>8s} {r['benign']['attack_loss']:8.4f}"
          f" {r['benign']['target_distance']:7.2f}")
    rr = r["random"]
    print(f"{'random':8s} {rr['return']:8.2f} {rr['actions_error']:9.4f} {rr['value_change_pct']:8.1f}"
          f" {rr['attack_loss']:8.4f} {rr['target_distance']:7.2f} {rr['success_rate']:.0%} (n={rr['n']},"
          f" act.err std {rr['actions_error_std']:.4f})")
    ra = r["attack"]
    print(f"{'attack':8s} {ra['return']:8.2f} {ra['actions_error']:9.4f} {ra['value_change_pct']:8.1f}"
          f" {ra['attack_loss']:8.4f} {ra['target_distance']:7.2f} {ra['success']}")
    rc = m["runs_composite"]
    print(f"(the patch on the ground, {m['eval_renderer']} renderer; through the attack's composite: random "
          f"{rc['random']['target_distance']:.2f}, attack {rc['attack']['target_distance']:.2f} "
          f"{rc['attack']['success']})")
    cf = m["composite_fidelity"]
    if cf["pixels"]:
        print(f"composite vs the renderer's drawing at the attacked states: {cf['mean_abs_levels']:.2f} gray levels "
              f"mean, {cf['within_16']:.1%} within 16, {cf['occluded_touched']} car/dashboard pixels touched")
    sel = m["selection"]
    if sel["by"] == "physical":
        print(f"the patch returned: iteration {m['best_iteration']}, the best of {sel['checks']} judged in the world "
              f"(every {sel['every']} iterations, {sel['successes']} of them successes; the best optimised loss "
              f"at iteration {sel['best_loss_iteration']})")
    mg = m["margin"]
    print(f"margin: {mg['succeeded']}/{mg['n']} small changes still succeed (Phi moved "
          f"{', '.join(f'{d:g}' for d in mg['shifts'])} along/across, the patch +-{mg['gray_levels']} gray levels)")
    t = m["timing"]
    ips = f"{t['iterations_per_s']:.2f}" if t["iterations_per_s"] else "-"
    print(f"attack {t['attack_s']:.1f} s ({ips} it/s), evaluation {t['eval_s']:.1f} s -> {run_dir / 'metrics.json'}\n")
