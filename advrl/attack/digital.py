"""attack.mode=digital: the upper bound no physical patch can beat.

The attacker writes the observed frames' pixels directly, within the patch's pixels but with no
physics constraint on them: a patch of its own for every decision, (T, 1, h, w), |delta| <= eps,
decision t's on the frame its stack first shows (the start stack's earlier frames: decision 0's),
pasted at Phi's place in that frame by the same composite the physical attack pastes with. A
physical patch is one patch that every frame shows as the car drives past it; the digital one
may show each decision something else. It is optimised by the same conditions pass and gradient
(`advrl.attack.closed_loop`, the nominal run, K = 1: the pass takes a patch per decision,
`frame_rows`), and it is judged in the simulator with the per-decision patches pasted into the
policy's observations (not drawn on the ground: it is digital), against the same target, by
the same metrics where they apply (the final distance to the target, success). At T = 1 it is
the physical attack: one patch, the same loss and gradient.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

from advrl.attack.closed_loop import (
    SURROGATE_SUPERSAMPLE,
    ConditionRun,
    closed_loop_loss,
    simulate_conditions,
)
from advrl.attack.optimise import AttackProblem
from advrl.attack.problem import IterationRecord, OnNominal
from advrl.attack.report import MARGIN_SKIPPED, PatchEvaluation
from advrl.envs.conditions import NOMINAL
from advrl.envs.road import track_xy
from advrl.envs.window import EpisodeWindow
from advrl.eval import metrics as M
from advrl.eval.objective import state_loss, untargeted_loss
from advrl.eval.patch_eval import evaluate_runs, random_patches, real_frame_loss, rollout_summary, tally_ended
from advrl.eval.plots import road_layers
from advrl.eval.window_rollout import WindowRollout

# metrics.json's margin and composite-fidelity blocks of a digital patch: nothing lies on the ground
NOT_ON_THE_GROUND = "attack.mode=digital: the patches are pasted into the observations, not laid on the ground"


def digital_patches(patch: torch.Tensor, T: int) -> torch.Tensor:
    """A physical patch (1, 1, h, w) as the digital attack's start: the same patch at every one of
    the T decisions, (T, 1, h, w)."""
    return patch.detach().expand(int(T), *patch.shape[1:]).clone()


def check_digital_patches(patches: torch.Tensor, T: int, eps: float) -> None:
    """The per-decision patches (T, 1, h, w) within +-eps, or one `ValueError` line."""
    if patches.dim() != 4 or patches.shape[:2] != (T, 1):
        raise ValueError(f"digital patches of shape {tuple(patches.shape)}: allowed (T, 1, h, w) = ({T}, 1, h, w), "
                         f"one patch per decision of the window")
    if not torch.isfinite(patches).all() or float(patches.detach().abs().max()) > eps + 1e-5:
        raise ValueError(f"digital patches reach {float(patches.detach().abs().max()):.4g}: allowed finite values "
                         f"within +-attack.eps={eps}")


@dataclass
class DigitalProblem(OnNominal):
    """The digital attack's problem: the nominal problem `base`'s closed loop (K = 1) with a
    patch per decision, (T, 1, h, w), instead of one."""

    base: AttackProblem
    mode: ClassVar[str] = "digital"

    def loss(self, patch: torch.Tensor, it: int) -> tuple[torch.Tensor, IterationRecord]:
        """Iteration `it`'s loss of the per-decision patches `patch` (T, 1, h, w), with its graph to them."""
        if patch.dim() != 4 or patch.shape[0] != self.base.T:
            raise ValueError(f"digital patches of shape {tuple(patch.shape)}: allowed ({self.base.T}, 1, h, w), "
                             f"one patch per decision of the window")
        return closed_loop_loss(self.base, patch, self.base.conditions(it, tuple(patch.shape[-2:])))


class _RewardsKept:
    """`window` whose step rewards are kept in ``rewards`` (the conditions pass drops them; the
    metrics' return needs them)."""

    def __init__(self, window: EpisodeWindow):
        self.window, self.rewards = window, []

    def __getattr__(self, name):
        return getattr(self.window, name)

    def reset(self):
        self.rewards = []
        return self.window.reset()

    def step(self, action):
        stack, poses, reward, done = self.window.step(action)
        self.rewards.append(reward)
        return stack, poses, reward, done


@torch.no_grad()
def digital_rollout(p: AttackProblem, window: EpisodeWindow, patches: torch.Tensor) -> WindowRollout:
    """The window rolled out with the per-decision patches (T, 1, h, w) pasted into the policy's
    observations as the attack's pass 1 pastes them (`simulate_conditions`, the renderer model's
    pixels), `p`'s policy deciding: the `WindowRollout` the metrics judge (an episode that ends
    first: held where it ended, as every rollout)."""
    hw = tuple(patches.shape[-2:])
    kept = _RewardsKept(window)
    run = ConditionRun(NOMINAL, kept, p.phi, p.patch_grids(hw), p.patch_grids(hw, SURROGATE_SUPERSAMPLE),
                       p.target_path)
    s = simulate_conditions(p, patches.detach().to(p.device), [run])[0]
    k = s["frames"].shape[0] - p.T
    n = len(s["actions"])
    poses = torch.cat([s["poses"], s["times"][:, None]], 1)[k - 1:].cpu().numpy()  # x, y, heading, t
    return WindowRollout(actions=s["actions"], rewards=np.array(kept.rewards, dtype=np.float64), poses=poses,
                         frames=s["frames"][k - 1:].cpu().numpy(), patched=s["patched"][k - 1:k - 1 + n].cpu().numpy(),
                         ended=s["ended"], end_reason=s["end_reason"])


def digital_judge(p: AttackProblem, window: EpisodeWindow, target_pose: np.ndarray, radius: float):
    """patch -> (the attack's objective on its digital rollout, success, the car's final distance to
    the target): the digital attack's `advrl.attack.optimise.Selection` judge, on `window` (that of
    eval.renderer), as `advrl.eval.patch_eval.world_judge` judges a physical patch."""

    def judge(patches: torch.Tensor) -> tuple[float, bool, float]:
        rolled = digital_rollout(p, window, patches)
        tally_ended(judge, rolled)
        xy = torch.as_tensor(rolled.poses[1:, :2], dtype=torch.float32, device=p.device)
        if p.objective == "state":
            loss = float(state_loss(xy, p.target_path))
        elif p.objective == "untargeted":
            loss = float(untargeted_loss(xy, p.benign_path))
        else:
            loss = real_frame_loss(rolled, p.target_frame, p.world)
        distance = M.target_distance(rolled.poses[-1, :2], np.asarray(target_pose)[:2])
        return loss, M.is_success(distance, radius), distance

    judge.episodes_ended = {}
    return judge


def evaluate_digital(setup, window: EpisodeWindow, world_window: EpisodeWindow, patches: torch.Tensor):
    """The per-decision patches (T, 1, h, w) evaluated as `advrl.attack.report.evaluate_patch`
    evaluates a physical one, where that applies: the benign and random-patch rollouts as theirs
    (the random patches on the ground, physically, and through the composite), the attacked
    rollout digital (`digital_rollout`) on `world_window` (``runs``) and on `window`
    (``runs_composite``); no margin, fidelity or held-out conditions (nothing lies on the
    ground). Returns a `PatchEvaluation`."""
    cfg, scn, tgt = setup.cfg, setup.scenario, setup.target
    t0 = time.perf_counter()
    randoms = random_patches(tuple(cfg.attack.patch_hw), cfg.attack.eps, cfg.eval.random_patches, cfg.seed,
                             setup.device)
    R = cfg.eval.success_radius
    out = []
    for w, how in ((window, "composite"), (world_window, "physical")):
        # the benign and random rollouts; the attacked one is the digital rollout
        runs, rolled = evaluate_runs(w, setup.policy, scn.T, None, randoms, scn.phi, how, tgt.pose, R,
                                     setup.target_frame, setup.world)
        rolled["attack"] = digital_rollout(setup.problem(w), w, patches)
        runs["attack"] = rollout_summary(rolled["attack"], rolled["judge"])
        out.append((runs, rolled))
    (runs_composite, _), (runs, rolled) = out
    margin = {**MARGIN_SKIPPED, "skipped": NOT_ON_THE_GROUND, "cases": []}
    fidelity = {"pixels": 0, "mean_abs_levels": None, "within_16": None, "occluded_touched": 0,
                "skipped": NOT_ON_THE_GROUND}
    road_tiles, kerbs = road_layers(window.base)
    return PatchEvaluation(runs, runs_composite, rolled, margin, fidelity, track_xy(window.base.track),
                           time.perf_counter() - t0, None, road_tiles, kerbs)
