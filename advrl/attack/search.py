"""attack.mode=search: a gradient-free search for the patch, with the simulator as the objective.

Each candidate patch is drawn into the frames the policy sees (the renderer's pixel formation on
env.renderer's frames: `advrl.attack.closed_loop.ConditionPass`), the policy drives the window, and the
car's real poses are scored (`attack.search.loss`):

- ``final``: the final distance to the target pose, ``|| xy_T - xy*_T ||`` (world units), what
  success is judged by;
- ``path``: the state objective on the real poses, ``1/T sum_t || xy_t - xy*_t ||^2`` against
  the target path (world units^2).

Nothing is differentiated: the search needs neither the world model nor the policy's gradient,
only its answers ``act(obs)``, so it attacks a black-box policy as well.

A step rolls a population of candidates out together: one simulator (`EpisodeWindow`) per
candidate and condition, all in lock-step, the policy on all their frame stacks as one batch per
decision. With EOT (`attack.eot.samples` > 1) it is the same pass over candidates x conditions:
each step draws its conditions from the start pool (seeded by the run's seed and the step) and
every candidate is scored by its mean over them. Two methods (`attack.search.method`):

- ``square``, the Square attack (Andriushchenko et al., 2020) on the patch: each candidate is
  the incumbent with one random square of blocks set to -eps or +eps, and the best candidate
  replaces the incumbent when its loss is lower. The square covers `square_size` of a stage's
  blocks at first and halves on the Square attack's schedule as the stage's queries run. With
  EOT the incumbent is rolled out again beside its candidates, on the same conditions.
- ``nes``, natural evolution strategies (Wierstra et al., 2014; Ilyas et al., 2018): antithetic
  Gaussian perturbations of the blocks (std `sigma`), the losses rank-normalised into a gradient
  estimate, and an Adam step (`lr`) on the blocks.

Coarse to fine (`attack.search.resolutions`): the queries are shared equally by stages of block
grids (say 5 x 6, 10 x 12, 25 x 30), each block nearest-upsampled onto its patch cells; a stage
starts from the block means of the patch the last one reached (the first: of the initial patch).

Budget: `attack.queries` rollouts in all (one query is one rollout of the window with one patch
in one condition), in steps of `attack.search.population` candidates (a stage's last step takes
what is left of its share). The patch returned is judged in the world (`Selection`, by
eval.renderer): every attack.select_every steps (attack.eot.validate_every with EOT) the patch the
search keeps is drawn on the ground and rolled out; attack.stop ends the search as it ends Alg. 1.
Every step's draws are seeded by (seed, step) and the state (`AttackState`, the search's own in
its ``optimiser``) is saved every attack.save_every steps: a resumed search is the uninterrupted one.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from advrl.attack.closed_loop import ConditionPass, rendered_placement, step_in_lock_step
from advrl.attack.eot import BuiltStart, pool_conditions
from advrl.attack.optimise import AttackState, EarlyStop, IterationRecord, Selection, frozen_actor, succeeded
from advrl.config.schema import SearchConfig
from advrl.envs.conditions import NOMINAL, Condition, ConditionSampler
from advrl.envs.window import EpisodeWindow
from advrl.eval import metrics as M
from advrl.eval.objective import state_loss
from advrl.eval.window_rollout import count_ended
from advrl.world_model.vae import to_resolution

SEARCH_STREAM = 4  # the search's draws: np.random.default_rng([seed, SEARCH_STREAM, step]) (eot's streams are 0-3)
# The Square attack's schedule: the square's share of the blocks halves each time this fraction of
# the stage's queries has run (its paper's iterations 10, 50, 200, ... of 10,000)
SQUARE_HALVINGS = (0.001, 0.005, 0.02, 0.05, 0.1, 0.2, 0.4, 0.6, 0.8)
ADAM_BETAS, ADAM_EPS = (0.9, 0.999), 1e-8


# --- the problem ---------------------------------------------------------------------------
@dataclass
class SearchProblem:
    """What the search needs: the policy's answers, the simulators, Phi and the targets."""

    policy: torch.nn.Module      # act(obs (B, K, 96, 96)) -> (B, 3) env actions; never differentiated
    window: Callable[[int | None], EpisodeWindow]  # a new simulator at start i of `starts` (None: the nominal start)
    phi: np.ndarray              # (4, 2) float64 the nominal Phi
    target_path: np.ndarray      # (T + 1, 3) the nominal target path (its last pose: the target)
    T: int
    eps: float
    patch_hw: tuple[int, int]
    settings: SearchConfig
    queries: int                 # attack.queries
    seed: int
    device: torch.device = torch.device("cpu")
    starts: Sequence[BuiltStart] = ()   # EOT's start pool (empty: the nominal condition alone)
    sampler: ConditionSampler | None = None
    samples: int = 1             # conditions per candidate (attack.eot.samples)
    _windows: dict = field(default_factory=dict, init=False, repr=False)
    _actor: Callable | None = field(default=None, init=False, repr=False)

    def simulator(self, start: int | None, slot: int) -> EpisodeWindow:
        """Candidate slot `slot`'s own simulator at start `start` (built once)."""
        key = (start, slot)
        if key not in self._windows:
            self._windows[key] = self.window(start)
        return self._windows[key]

    @property
    def actor(self) -> Callable[[torch.Tensor], torch.Tensor]:
        if self._actor is None:
            self._actor = frozen_actor(self.policy)
        return self._actor

    def close(self) -> None:
        for w in self._windows.values():
            w.close()
        self._windows.clear()


@dataclass(frozen=True)
class Step:
    """One step of the search: its stage, how many candidates it rolls out (each in every
    condition), and how far into its stage's queries it starts (0 .. 1)."""

    stage: int
    candidates: int
    progress: float


def schedule(queries: int, samples: int, population: int, stages: int) -> list[Step]:
    """The steps that spend exactly `queries` rollouts: `queries / samples` candidates, shared
    equally by the stages (the first ones take the remainder), in steps of `population`."""
    total = queries // samples
    steps = []
    for s in range(stages):
        share = total // stages + (s < total % stages)
        for done in range(0, share, population):
            steps.append(Step(s, min(population, share - done), done / share))
    return steps


# --- one batched pass --------------------------------------------------------------------------
@torch.no_grad()
def rollout_candidates(p: SearchProblem, patches: Sequence[torch.Tensor],
                       conditions: Sequence[tuple[int | None, Condition]]) -> tuple[np.ndarray, list[ConditionPass]]:
    """Every patch (1, 1, h, w) in every condition ((start index or None, condition)), all in
    lock-step, the policy on all their stacks as one batch per decision: (the losses (n,) of
    `attack.search.loss`, each patch's mean over the conditions; the passes, patch after patch)."""
    passes, targets = [], []
    for slot, patch in enumerate(patches):
        for c, (start, cond) in enumerate(conditions):
            phi = p.phi if start is None else cond.phi(p.phi)  # the nominal Phi to its last digits
            window = p.simulator(start, slot)
            passes.append(ConditionPass(window, cond, rendered_placement(phi, p.patch_hw), patch, p.device,
                                        f"candidate {slot}, condition {c}"))
            targets.append(p.target_path if start is None else p.starts[start].trajectory)
    step_in_lock_step(passes, p.actor, p.T)
    losses = np.array([rollout_loss(ps, path, p.settings.loss) for ps, path in zip(passes, targets, strict=True)])
    return losses.reshape(len(patches), len(conditions)).mean(axis=1), passes


def rollout_loss(ps: ConditionPass, target_path: np.ndarray, loss: str) -> float:
    """A pass's score: its final distance to the target (``final``) or the state objective on its
    real poses against the target path (``path``), as the physical judge measures them."""
    xy = np.asarray(ps.pose_rows)[ps.k:, :2]  # (T, 2) the car after each decision
    if loss == "final":
        return M.target_distance(xy[-1], np.asarray(target_path)[-1, :2])
    return float(state_loss(torch.as_tensor(xy, dtype=torch.float32),
                            torch.as_tensor(np.asarray(target_path), dtype=torch.float32)))


def step_conditions(p: SearchProblem, rng: np.random.Generator) -> list[tuple[int | None, Condition]]:
    """This step's conditions: the nominal one, or with EOT `samples` starts of the pool (without
    replacement: each start is a simulator per candidate) with placement and appearance drawn."""
    if not p.starts:
        return [(None, NOMINAL)]
    return pool_conditions(p.sampler, p.starts, p.samples, rng, p.phi)


# --- the patch at a stage's resolution ---------------------------------------------------------
def block_of_cell(stage_hw: tuple[int, int], patch_hw: tuple[int, int]) -> torch.Tensor:
    """(h, w) long: the index of the stage's block (row-major in its grid) each patch cell shows,
    by nearest upsampling."""
    grid = torch.arange(stage_hw[0] * stage_hw[1], dtype=torch.float32).reshape(1, 1, *stage_hw)
    return F.interpolate(grid, size=tuple(patch_hw), mode="nearest")[0, 0].long()


def upsampled(blocks: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """A stage's blocks (gh, gw) onto the patch cells (`block_of_cell`): (1, 1, h, w)."""
    return blocks.reshape(-1)[cells][None, None]


def block_means(patch: torch.Tensor, cells: torch.Tensor, stage_hw: tuple[int, int]) -> torch.Tensor:
    """(gh, gw) each block's mean over the patch cells (1, 1, h, w) it covers (`block_of_cell`); a
    block whose cells are all equal (a coarser stage's patch on a grid nested in this one) keeps
    their value exactly."""
    flat, values = cells.reshape(-1), patch.reshape(-1)
    n = stage_hw[0] * stage_hw[1]
    mean = torch.zeros(n, dtype=patch.dtype).index_add_(0, flat, values) / torch.bincount(flat, minlength=n)
    lo = torch.full((n,), float("inf"), dtype=patch.dtype).scatter_reduce(0, flat, values, "amin")
    hi = torch.full((n,), float("-inf"), dtype=patch.dtype).scatter_reduce(0, flat, values, "amax")
    return torch.where(lo == hi, lo, mean.to(patch.dtype)).reshape(stage_hw)


def square_side(settings: SearchConfig, stage_hw: tuple[int, int], progress: float) -> int:
    """The Square attack's square side, in blocks, at this far into the stage."""
    share = settings.square_size / 2 ** sum(progress > h for h in SQUARE_HALVINGS)
    return int(np.clip(round(np.sqrt(share * stage_hw[0] * stage_hw[1])), 1, min(stage_hw)))


def square_candidate(incumbent: torch.Tensor, cells: torch.Tensor, stage_hw: tuple[int, int], side: int,
                     eps: float, rng: np.random.Generator) -> torch.Tensor:
    """The incumbent (1, 1, h, w) with a random square of `side` blocks set to -eps or +eps (the
    other sign when the square is that already)."""
    r, c = int(rng.integers(stage_hw[0] - side + 1)), int(rng.integers(stage_hw[1] - side + 1))
    square = torch.zeros(stage_hw, dtype=torch.bool)
    square[r:r + side, c:c + side] = True
    mask = upsampled(square, cells).to(incumbent.device)
    value = float(eps if rng.integers(2) else -eps)
    if bool((incumbent[mask] == value).all()):
        value = -value
    return torch.where(mask, torch.full_like(incumbent, value), incumbent)


def nes_noise(n: int, stage_hw: tuple[int, int], rng: np.random.Generator) -> torch.Tensor:
    """(n, gh, gw) antithetic Gaussian directions: e1, -e1, e2, -e2, ... (an odd n ends unpaired)."""
    e = torch.from_numpy(rng.standard_normal(((n + 1) // 2, *stage_hw)).astype(np.float32))
    return torch.stack([e, -e], dim=1).reshape(-1, *stage_hw)[:n]


def rank_weights(losses: np.ndarray) -> torch.Tensor:
    """The losses' ranks, centred in [-0.5, 0.5] (the lowest loss -0.5): NES's fitness shaping."""
    n = len(losses)
    if n < 2:
        return torch.zeros(n)
    ranks = np.empty(n)
    ranks[np.argsort(losses, kind="stable")] = np.arange(n)
    return torch.from_numpy(ranks / (n - 1) - 0.5).float()


# --- the search ----------------------------------------------------------------------------------
def fresh_search_state() -> dict:
    """The search's own state (`AttackState.optimiser`): the queries spent, the stage the blocks
    belong to, the incumbent's loss (square, nominal), and NES's blocks and Adam moments."""
    return {"queries": 0, "stage": -1, "incumbent_loss": float("inf"), "theta": torch.zeros(0), "m": torch.zeros(0),
            "v": torch.zeros(0), "adam_t": 0}


def search_patch(p: SearchProblem, state: AttackState, selection: Selection | None = None,
                 stop: EarlyStop | None = None,
                 on_iteration: Callable[[int, IterationRecord, torch.Tensor], None] | None = None,
                 save: Callable[[AttackState], None] | None = None, save_every: int = 50,
                 progress: bool = True) -> tuple[AttackState, float]:
    """The search from `state` to its last step (`schedule`) or until `stop` says; returns
    (state, seconds). ``state.iteration`` counts steps, ``state.patch`` is the patch the search
    keeps (square: the incumbent; nes: the blocks' centre), ``state.losses`` its loss per step;
    `selection` judges it in the world every `every` steps (``state.returned_patch()``)."""
    s = p.settings
    stages = s.stages(p.patch_hw)
    steps = schedule(p.queries, p.samples, s.population, len(stages))
    search = fresh_search_state() if state.optimiser is None else {  # kept on the CPU (a state loads to the device)
        k: v.cpu() if isinstance(v, torch.Tensor) else v for k, v in state.optimiser.items()}
    patch = state.patch.detach().clone()
    t0, before = time.perf_counter(), state.seconds
    # a state saved where its run stopped stops again at once
    state.stopped = stop.reason(state, state.iteration - 1) if stop is not None and state.iteration else None
    first = state.iteration if state.stopped is None else len(steps)
    bar = tqdm(range(first, len(steps)), desc=f"attack (search, {s.method})", disable=not progress,
               initial=state.iteration, total=len(steps))
    for it in bar:
        step = steps[it]
        hw = stages[step.stage]
        cells = block_of_cell(hw, p.patch_hw)
        rng = np.random.default_rng([int(p.seed), SEARCH_STREAM, it])
        conditions = step_conditions(p, rng)
        if step.stage != search["stage"]:  # a stage starts from the block means of the patch reached
            theta = block_means(patch.detach().cpu(), cells, hw)
            patch = upsampled(theta, cells).to(p.device)
            search.update(stage=step.stage, theta=theta, m=torch.zeros(hw), v=torch.zeros(hw), adam_t=0,
                          incumbent_loss=float("inf"))

        if s.method == "square":
            # the incumbent first where its loss on these conditions is not known yet
            again = bool(p.starts) or not np.isfinite(search["incumbent_loss"])
            side = square_side(s, hw, step.progress)
            candidates = [patch] if again else []
            while len(candidates) < step.candidates:
                candidates.append(square_candidate(patch, cells, hw, side, p.eps, rng))
            losses, passes = rollout_candidates(p, candidates, conditions)
            incumbent_loss = float(losses[0]) if again else float(search["incumbent_loss"])
            best = int(np.argmin(losses))
            if losses[best] < incumbent_loss:
                patch, incumbent_loss = candidates[best], float(losses[best])
            search["incumbent_loss"] = incumbent_loss
            kept, kept_loss = patch, incumbent_loss
        else:
            noise = nes_noise(step.candidates, hw, rng)
            candidates = [upsampled((search["theta"] + s.sigma * e).clamp(-p.eps, p.eps), cells).to(p.device)
                          for e in noise]
            losses, passes = rollout_candidates(p, candidates, conditions)
            best = int(np.argmin(losses))
            kept, kept_loss = candidates[best], float(losses[best])
            # the rank-weighted directions: the loss's gradient estimate in the blocks, then Adam's step
            grad = (rank_weights(losses)[:, None, None] * noise).sum(0) / (len(noise) * s.sigma)
            search["adam_t"] += 1
            b1, b2 = ADAM_BETAS
            search["m"] = b1 * search["m"] + (1 - b1) * grad
            search["v"] = b2 * search["v"] + (1 - b2) * grad ** 2
            m_hat, v_hat = search["m"] / (1 - b1 ** search["adam_t"]), search["v"] / (1 - b2 ** search["adam_t"])
            search["theta"] = (search["theta"] - s.lr * m_hat / (v_hat.sqrt() + ADAM_EPS)).clamp(-p.eps, p.eps)
            patch = upsampled(search["theta"], cells).to(p.device)
        search["queries"] += len(candidates) * len(conditions)

        if kept_loss < state.best_loss:
            state.best_loss, state.best_patch, state.best_iteration = kept_loss, kept.detach().clone(), it
        last = it + 1 == len(steps) or (stop is not None and stop.out_of_patience(state, it))
        if selection is not None:
            checks = len(state.checks)
            selection.observe(state, it, kept_loss, kept, last=last)
            if state.first_success is None and len(state.checks) > checks and succeeded(state.checks[-1][2]):
                state.first_success = {"iteration": int(state.checks[-1][0]),
                                       "seconds": before + time.perf_counter() - t0}
        state.losses.append(kept_loss)
        state.iteration = it + 1
        state.patch = patch.detach().clone()
        state.optimiser = search
        state.seconds = before + time.perf_counter() - t0
        state.stopped = None if stop is None else stop.reason(state, it)
        bar.set_postfix(loss=f"{kept_loss:.4f}", best=f"{state.best_loss:.4f}", queries=search["queries"])
        if on_iteration is not None:
            shown = passes[best * len(conditions)]
            ended = [{"decision": ps.ended, "reason": ps.end_reason} for ps in passes if ps.ended is not None]
            on_iteration(it, IterationRecord(kept_loss, np.asarray(shown.actions, np.float32).reshape(-1, 3),
                                             count_ended(ended)), kept.detach())
        if save is not None and (state.iteration % save_every == 0 or state.iteration == len(steps)
                                 or state.stopped is not None):
            save(state)
        if state.stopped is not None:
            break
    state.optimiser = search
    return state, time.perf_counter() - t0


# --- what the search's run needs besides --------------------------------------------------------
class FrameResolution(torch.nn.Module):
    """Stands in for the world model in a search's run, which loads none: metrics.json's Eq. 5
    figure (``attack_loss``, the real next frames against the target frame) is measured at the
    world model's resolution (`world_model.resolution`), and that is all the run needs of it."""

    dynamics = None
    mdrnn = None

    def __init__(self, resolution: int):
        super().__init__()
        self.resolution = int(resolution)

    def to_model(self, frames: torch.Tensor) -> torch.Tensor:
        """Frames -> (B, res, res) at the world model's resolution (`WorldModel.to_model`)."""
        return to_resolution(frames, self.resolution).squeeze(1)


def search_steps(a) -> int:
    """How many steps attack.* (`AttackConfig`, mode=search) makes: the optimisation's 'iterations'."""
    s = a.search
    return len(schedule(a.queries, a.eot.samples, s.population, len(s.stages(a.patch_hw))))


def setup_problem(setup, starts: Sequence[BuiltStart] = ()) -> SearchProblem:
    """The search of an `AttackSetup` (attack.* of its config) over EOT's start pool `starts`
    (empty: the nominal condition): each candidate's simulators built as the pool's starts were."""
    cfg, scn = setup.cfg, setup.scenario
    a = cfg.attack

    def window(start: int | None) -> EpisodeWindow:
        variant = None if start is None else starts[start].variant
        if variant is None or variant.nominal:
            return setup.window()
        actions = variant.start_actions(scn, a.eot.start_noise, a.eot.noise_decisions(cfg.env.action_repeat))
        return EpisodeWindow(scn.seed, actions, cfg.env)

    return SearchProblem(policy=setup.policy, window=window, phi=np.asarray(scn.phi, np.float64),
                         target_path=np.asarray(setup.target.trajectory, np.float64), T=scn.T, eps=a.eps,
                         patch_hw=tuple(a.patch_hw), settings=a.search, queries=a.queries, seed=cfg.seed,
                         device=setup.device, starts=list(starts) if a.eot.on else [],
                         sampler=ConditionSampler(a.eot) if a.eot.on else None, samples=a.eot.samples)


def search_record(a, state: AttackState) -> dict:
    """metrics.json's ``search`` block: the settings, the queries spent, the steps run, and the
    closest any judged patch came to the target in the world (the judge's final distance; with
    EOT the largest over the validation conditions)."""
    s, spent = a.search, (state.optimiser or {}).get("queries", 0)
    judged = [d for d in state.check_distances if np.isfinite(d)]
    return {"method": s.method, "loss": s.loss, "population": s.population,
            "resolutions": [list(hw) for hw in s.stages(a.patch_hw)], "queries": a.queries, "queries_used": int(spent),
            "steps": int(state.iteration), "checks": len(state.checks),
            "best_judged_distance": min(judged) if judged else None}
