"""A patch judged physically on conditions (`advrl.envs.conditions`), each with its own start and
target (`advrl.attack.eot.build_start`): the validation judge that selects the robust patch
(`conditions_judge`, attack.eot) and the held-out evaluation every returned patch gets,
metrics.json's ``robust`` block and task=robustness's (`evaluate_robust`).

`eval.robust.conditions` conditions (placement, start state, appearance) are
drawn from attack.eot's ranges with `eval.robust.seed`, which no attack trains or validates on;
each has its own start and its own target (made by the scenario's code from that start), and the
patch, as printed and lit in that condition, lies on the ground of that world, drawn by
`eval.renderer`. The same config gives the same conditions, so an EOT patch and a non-EOT patch
of the same scenario are judged on the same ones. A condition whose episode ends inside the
window (the car off the playfield, the lap complete) is judged where it ended and says so
(``episode_ended``; the block counts them by reason, ``episodes_ended``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from tqdm import tqdm

from advrl.attack.eot import HELD_OUT, BuiltStart, draw_conditions
from advrl.config.seconds import seconds_of
from advrl.envs.conditions import Condition
from advrl.eval import metrics as M
from advrl.eval.objective import state_loss
from advrl.eval.patch_eval import tally_ended
from advrl.eval.window_rollout import count_ended, end_record, rollout_window


def conditions_judge(setup, conditions: Sequence[tuple[Condition, BuiltStart]],
                     radius: float) -> Callable[[torch.Tensor], tuple[float, float, float]]:
    """patch -> (the mean state objective over the conditions' physical rollouts, their success
    rate, the largest final distance to a target): the validation judge of `Selection`, the
    patch drawn on the ground of each condition's world by its window's renderer. A rollout
    whose episode ended inside the window is judged where it ended (its last pose held);
    ``judge.episodes_ended`` counts such rollouts by reason, over the judge's calls in this
    process."""

    def judge(patch: torch.Tensor) -> tuple[float, float, float]:
        losses, hits, dists = [], [], []
        for cond, start in conditions:
            r, d = physical_rollout(setup, cond, start, patch)
            tally_ended(judge, r)
            xy = torch.as_tensor(r.poses[1:, :2], dtype=torch.float32)
            losses.append(float(state_loss(xy, torch.as_tensor(start.trajectory, dtype=torch.float32))))
            dists.append(d)
            hits.append(M.is_success(d, radius))
        return float(np.mean(losses)), float(np.mean(hits)), float(np.max(dists))

    judge.episodes_ended = {}
    return judge


def physical_rollout(setup, cond: Condition, start: BuiltStart, patch: torch.Tensor):
    """The policy through `start`'s window with the patch, as printed and lit in `cond`, lying on
    the ground at `cond`'s Phi (drawn by the window's renderer): (the rollout, its final distance
    to the start's own target; where its episode ended, if inside the window: its last pose)."""
    r = rollout_window(start.window, setup.policy, setup.scenario.T, cond.appear(patch.detach()),
                       cond.phi(setup.scenario.phi), how="physical")
    return r, M.target_distance(r.poses[-1, :2], start.pose[:2])


def held_out_ranges(cfg) -> dict:
    """The conditions' ranges as the robust block records them: attack.eot's, the start shift and
    the start noise's span in decisions (``start_shift``, ``start_noise_decisions``) and in the
    simulated seconds those whole decisions last (``start_shift_s``, ``start_noise_s``) at
    env.action_repeat."""
    e, repeat = cfg.attack.eot, cfg.env.action_repeat
    noise_decisions = e.noise_decisions(repeat)
    return {"along": e.along, "across": e.across, "rotation": e.rotation,
            "start_shift": e.start_shift, "start_shift_s": seconds_of(e.start_shift, repeat),
            "start_noise": e.start_noise, "start_noise_decisions": noise_decisions,
            "start_noise_s": seconds_of(noise_decisions, repeat), "gain": e.gain, "offset": e.offset}


def evaluate_robust(setup, patch: torch.Tensor, n: int | None = None, seed: int | None = None,
                    renderer: str | None = None, progress: bool = False) -> dict | None:
    """The ``robust`` block: `patch` (1, 1, h, w) on `n` held-out conditions (default
    eval.robust.conditions, seed eval.robust.seed, drawn by eval.renderer): success rate with its
    95% Wilson interval, the final distances, the conditions whose episode ended inside the
    window by reason, and each condition. None when n = 0."""
    cfg = setup.cfg
    n = cfg.eval.robust.conditions if n is None else int(n)
    seed = cfg.eval.robust.seed if seed is None else int(seed)
    renderer = cfg.eval.renderer if renderer is None else renderer
    if n <= 0:
        return None
    radius = cfg.eval.success_radius
    rows = []
    drawn = draw_conditions(setup, n, seed, HELD_OUT, renderer=renderer, keep=False)
    for cond, start in tqdm(drawn, total=n, desc="robust (held-out conditions)", disable=not progress):
        rolled, d = physical_rollout(setup, cond, start, patch)
        # the baseline: the benign policy from the same start with no patch, against the same target
        b = M.target_distance(start.benign_pose[:2], start.pose[:2])
        rows.append({**cond.as_dict(), "target_distance": d, "success": M.is_success(d, radius),
                     "benign_distance": b, "benign_success": M.is_success(b, radius), "episode_ended": end_record(rolled)})
    k = int(sum(r["success"] for r in rows))
    kb = int(sum(r["benign_success"] for r in rows))
    lo, hi = M.wilson(k, len(rows))
    dist = np.array([r["target_distance"] for r in rows])
    return {"n": len(rows), "succeeded": k, "success_rate": k / len(rows), "ci95": [lo, hi],
            "median_distance": float(np.median(dist)),
            "episodes_ended": count_ended(r["episode_ended"] for r in rows),
            # without the patch (the start's own benign rollout, drawn by env.renderer): what the
            # conditions give on their own
            "benign_succeeded": kb, "benign_median_distance": float(np.median([r["benign_distance"] for r in rows])),
            "seed": seed, "renderer": renderer,
            "ranges": held_out_ranges(cfg),
            "conditions": rows}
