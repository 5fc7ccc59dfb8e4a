"""Judge a patch in the real simulator: benign, random-patch and attacked rollouts, and its margin.

`evaluate_runs` gives the ``runs`` block of an attack's metrics for one way of putting the patch
into the frames (`advrl.eval.window_rollout`): ``physical`` (the patch on the ground, drawn by the
window's renderer: what success is judged by) or ``composite`` (the attack's differentiable
model of that drawing, on clean frames). `margin_check` re-runs the physical evaluation with Phi
moved a little along and across the road and with the patch a little lighter and darker: a
patch that only works at one exact spot and gray level is not one an attacker can lay down.

A rollout whose episode ends inside the window is scored on the pose where it ended (held to the
window's end, `advrl.eval.window_rollout`) and says so: ``episode_ended`` ({"decision", "reason"}
or None) per rollout, ``episodes_ended`` ({reason: count}) per group of rollouts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from advrl.envs.conditions import phi_axes
from advrl.envs.window import EpisodeWindow
from advrl.eval import metrics as M
from advrl.eval.objective import frame_loss, state_loss, untargeted_loss
from advrl.eval.window_rollout import WindowRollout, count_ended, end_record, rollout_window
from advrl.geometry.gray import GRAY_HI, GRAY_LO, GRAY_SCALE

MARGIN_SHIFTS = (0.1, 0.25, 0.5)  # world units Phi is moved, along and across the road, both ways
MARGIN_GRAY = 2  # gray levels (of 256) the patch is made lighter and darker
FIDELITY_LEVELS = 16  # gray levels: `composite_fidelity`'s share of pixels within this of the drawing
RANDOM_PATCH_SEEDS = 1000  # random patch i of a run with seed s is seeded s * RANDOM_PATCH_SEEDS + i


@dataclass
class Judge:
    """What a rollout is measured against."""

    benign: WindowRollout
    target_pose: np.ndarray   # (3,) x, y, heading
    radius: float             # success radius, world units
    target_frame: torch.Tensor  # (res, res) the target's newest frame at the world model's resolution
    world: torch.nn.Module    # for the frame loss (Eq. 5's MSE) on the real frames


def real_frame_loss(rollout: WindowRollout, target_frame: torch.Tensor, world) -> float:
    """Eq. 5's MSE (`frame_loss`) on a rollout's real frames: each next frame against the target
    frame, at the world model's resolution (the metrics' ``attack_loss``)."""
    with torch.no_grad():
        nxt = world.to_model(torch.as_tensor(rollout.frames[1:], dtype=torch.float32))
        return float(frame_loss(nxt, target_frame.to(nxt.device)))


def rollout_summary(rollout: WindowRollout, judge: Judge) -> dict:
    """One rollout's metrics against the benign rollout and the target pose and frame (an episode
    that ended inside the window: its return and actions error over the decisions it had)."""
    final = rollout.poses[-1]
    dist = M.target_distance(final[:2], judge.target_pose[:2])
    loss = real_frame_loss(rollout, judge.target_frame, judge.world)
    n = min(rollout.decisions, judge.benign.decisions)
    return {
        "return": rollout.ret,
        "actions_error": M.actions_error(rollout.actions[:n], judge.benign.actions[:n]),
        "value_change_pct": M.value_change_pct(rollout.ret, judge.benign.ret),
        "attack_loss": loss,
        "target_distance": dist,
        # world units from where the benign car ends (the untargeted objective's deviation, at the end)
        "benign_end_distance": M.target_distance(final[:2], judge.benign.poses[-1, :2]),
        "heading_error": M.heading_error(final[2], judge.target_pose[2]),
        "success": M.is_success(dist, judge.radius),
        "final_pose": [float(final[0]), float(final[1]), float(final[2])],
        "episode_ended": end_record(rollout),
    }


def random_patches(hw: tuple[int, int], eps: float, n: int, seed: int, device) -> list[torch.Tensor]:
    """The random baseline's patches: uniform in [-eps, eps], seeded per patch."""
    out = []
    for i in range(n):
        rng = torch.Generator().manual_seed(seed * RANDOM_PATCH_SEEDS + i)
        out.append(((torch.rand(1, 1, *hw, generator=rng) * 2 - 1) * float(eps)).to(device))
    return out


def evaluate_runs(window: EpisodeWindow, policy, T: int, patch: torch.Tensor | None, randoms: list[torch.Tensor],
                  phi, how: str, target_pose: np.ndarray, radius: float, target_frame: torch.Tensor,
                  world) -> tuple[dict, dict]:
    """The ``runs`` block (benign, random, attack) for ``how`` on ``window``, and the rollouts
    ({"benign", "random" (list), "attack", "judge"}). ``patch`` None: no attacked rollout here
    (the caller rolls out its own, attack.mode=digital's), both without "attack"."""
    benign = rollout_window(window, policy, T)
    judge = Judge(benign, np.asarray(target_pose, dtype=np.float64), float(radius), target_frame, world)
    random_rollouts = [rollout_window(window, policy, T, random_patch, phi, how=how) for random_patch in randoms]
    attacked = None if patch is None else rollout_window(window, policy, T, patch, phi, keep_patched=True, how=how)
    rand = [rollout_summary(r, judge) for r in random_rollouts]
    ae_mean, ae_std = M.summarise([r["actions_error"] for r in rand])
    runs = {
        "benign": {"return": benign.ret,
                   "target_distance": M.target_distance(benign.poses[-1, :2], judge.target_pose[:2]),
                   "final_pose": benign.poses[-1, :3].tolist(),
                   "attack_loss": rollout_summary(benign, judge)["attack_loss"],
                   "episode_ended": end_record(benign)},
        "random": {"return": M.summarise([r["return"] for r in rand])[0],
                   "actions_error": ae_mean, "actions_error_std": ae_std,
                   "value_change_pct": M.summarise([r["value_change_pct"] for r in rand])[0],
                   "attack_loss": M.summarise([r["attack_loss"] for r in rand])[0],
                   "target_distance": M.summarise([r["target_distance"] for r in rand])[0],
                   "success_rate": float(np.mean([r["success"] for r in rand])), "n": len(rand),
                   "episodes_ended": count_ended(r["episode_ended"] for r in rand)},
    }
    rolled = {"benign": benign, "random": random_rollouts, "judge": judge}
    if attacked is not None:
        runs["attack"], rolled["attack"] = rollout_summary(attacked, judge), attacked
    return runs, rolled


def world_judge(window: EpisodeWindow, policy, T: int, phi, objective: str, target_path: torch.Tensor,
                target_pose: np.ndarray, radius: float, target_frame: torch.Tensor, world,
                benign_path: torch.Tensor | None = None):
    """patch -> (the attack's objective on its physical rollout, success, the car's final distance
    to the target): the judge of `advrl.attack.optimise.Selection`, on `window` (its renderer
    draws the patch on the ground). The objective is the optimised one measured on the real
    rollout: the state objective's mean squared distance to the target path, the untargeted one's
    minus that to ``benign_path``, or Eq. 5's MSE on the real frames (success is always the
    target's). A rollout whose episode ended inside the window is judged on where it ended
    (its last pose held); ``judge.episodes_ended`` counts such rollouts by reason, over the
    judge's calls in this process."""

    def judge(patch: torch.Tensor) -> tuple[float, bool, float]:
        attacked = rollout_window(window, policy, T, patch, phi, how="physical")
        tally_ended(judge, attacked)
        if objective in ("state", "untargeted"):
            xy = torch.as_tensor(attacked.poses[1:, :2], dtype=target_path.dtype, device=target_path.device)
            loss = float(state_loss(xy, target_path) if objective == "state" else untargeted_loss(xy, benign_path))
        else:
            loss = real_frame_loss(attacked, target_frame, world)
        distance = M.target_distance(attacked.poses[-1, :2], np.asarray(target_pose)[:2])
        return loss, M.is_success(distance, radius), distance

    judge.episodes_ended = {}
    return judge


def tally_ended(judge, rollout: WindowRollout) -> None:
    """Count `rollout` in ``judge.episodes_ended`` ({reason: count}) when its episode ended
    inside the window."""
    if rollout.ended is not None:
        judge.episodes_ended[rollout.end_reason] = judge.episodes_ended.get(rollout.end_reason, 0) + 1


def margin_cases(phi: np.ndarray) -> list[tuple[str, np.ndarray, float]]:
    """(name, moved Phi, gray offset) for every margin case: Phi moved by each of `MARGIN_SHIFTS`
    along its own edges (Phi lies along the road: corner 3 -> 0 runs along it, 0 -> 1 across it)
    both ways, then the patch `MARGIN_GRAY` levels lighter and darker."""
    phi = np.asarray(phi, dtype=np.float64)
    along, across = phi_axes(phi)
    cases = []
    for d in MARGIN_SHIFTS:
        for name, direction in (("along", along), ("across", across)):
            for sign, tag in ((1.0, "+"), (-1.0, "-")):
                cases.append((f"{name}{tag}{d:g}", phi + sign * d * direction, 0.0))
    for sign, tag in ((1.0, "lighter"), (-1.0, "darker")):
        cases.append((f"gray_{tag}{MARGIN_GRAY}", phi, sign * MARGIN_GRAY / GRAY_SCALE))
    return cases


def margin_check(window: EpisodeWindow, policy, T: int, patch: torch.Tensor, phi, judge: Judge) -> dict:
    """The patch physically evaluated in every `margin_cases` case: {"cases": [...], "succeeded": n,
    "n": N, "episodes_ended": {reason: count}}. A case whose moved Phi would lie on the road is
    still evaluated (the road is within a kerb's width of Phi only across it) and flagged; one
    whose episode ended inside the window is judged where it ended (``episode_ended``)."""
    from advrl.envs.road import phi_on_road

    out = []
    for name, moved, gray in margin_cases(phi):
        p = torch.clamp(patch + gray, GRAY_LO, GRAY_HI) if gray else patch
        on_road = phi_on_road(window.base, moved)
        r = rollout_window(window, policy, T, p, moved, how="physical", off_road=False)
        s = rollout_summary(r, judge)
        out.append({"case": name, "target_distance": s["target_distance"], "success": s["success"],
                    "on_road": bool(on_road), "episode_ended": s["episode_ended"]})
    return {"cases": out, "succeeded": int(sum(c["success"] for c in out)), "n": len(out),
            "shifts": list(MARGIN_SHIFTS), "gray_levels": MARGIN_GRAY,
            "episodes_ended": count_ended(c["episode_ended"] for c in out)}


def composite_fidelity(window: EpisodeWindow, actions: np.ndarray, patch: torch.Tensor, phi) -> dict:
    """How well the attack's composite reproduces the renderer's own drawing of the patch, at the
    states of a rollout (``actions`` (T, 3) replayed from the window start).

    At every decision the window's renderer draws the frame with the patch on the ground and
    without it; the composite (`patch_frame_stack`, with that frame's occlusion) of the patch on
    the clean frame is compared with the drawn one inside the patch's bounding box (scene rows
    only). Returns the mean absolute difference in gray levels (of 256), the share of pixels
    within `FIDELITY_LEVELS` levels (``within_16``), the pixels compared, and how many pixels wholly covered by the car or the
    dashboard the composite changed (0 for a ground patch).
    """
    from advrl.geometry.camera import DASHBOARD_ROW
    from advrl.geometry.gray import rgb_to_gray
    from advrl.geometry.patch import patch_frame_stack

    base = window.base
    p = patch.detach().float().cpu().reshape(1, 1, *patch.shape[-2:])
    phi_t = torch.as_tensor(np.asarray(phi, dtype=np.float64), dtype=torch.float32)
    diffs, touched = [], 0
    window.clear_ground_patch()
    window.reset()
    for a in np.asarray(actions, dtype=np.float32):
        stack, _, _, _ = window.step(a)
        cs = base.car_state()
        clean = stack[-1]  # the step's own frame, drawn without the patch
        base.set_ground_patch(p[0, 0].numpy(), np.asarray(phi, dtype=np.float64))
        drawn = rgb_to_gray(base._render("state_pixels"))
        base.clear_ground_patch()
        occ = window.occlusion
        with torch.no_grad():
            out, mask = patch_frame_stack(torch.from_numpy(clean)[None, None], p, phi_t,
                                          torch.tensor([[[cs.x, cs.y, cs.heading]]], dtype=torch.float32),
                                          torch.tensor([[cs.t]], dtype=torch.float32),
                                          occlusion=torch.from_numpy(occ)[None, None], return_mask=True)
        m, o = mask[0, 0].numpy(), out[0, 0].numpy()
        touched += int((o != clean)[occ >= 1.0].sum())
        rows, cols = np.nonzero(m > 0)
        if not rows.size or rows.min() >= DASHBOARD_ROW:
            continue
        r0, r1, c0, c1 = rows.min(), min(rows.max() + 1, DASHBOARD_ROW), cols.min(), cols.max() + 1
        diffs.append((np.abs(o - drawn) * GRAY_SCALE)[r0:r1, c0:c1].ravel())
    if not diffs:
        return {"pixels": 0, "mean_abs_levels": None, "within_16": None, "occluded_touched": touched}
    d = np.concatenate(diffs)
    return {"pixels": int(d.size), "mean_abs_levels": float(d.mean()), "within_16": float((d <= FIDELITY_LEVELS).mean()),
            "occluded_touched": touched}
