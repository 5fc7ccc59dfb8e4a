"""Expectation over transformation (EOT, Athalye et al. 2018): the conditions a patch lying on
the ground will meet, and the attack's loss as their mean, all K of them in one batch.

A condition (`advrl.envs.conditions`) is one way the world can differ from the nominal window
the paper attacks: Phi's placement, the start state, the patch's appearance. Placements that
touch the road or its kerbs are drawn again (the threat model keeps the patch beside the road).

**Each condition has its own target path**, made by the scenario's own code (`make_target`)
from its own start: the target is the manoeuvre (leave the road on Phi's side and drive on beside
it), and from a start a decision later or with the car a little to one side the same final
point is a different manoeuvre, some of them out of reach; a shared pose would let those
conditions' losses dominate the mean. Success is judged against each condition's own target.

The training conditions draw their starts from a fixed pool of ``attack.eot.starts`` built starts
(each one replay of the episode, a benign rollout and the scripted target), K different ones per
iteration (each start is one simulator); placement and appearance are drawn afresh every iteration, seeded by the run's seed and the iteration (a
resumed run draws the same ones). The validation and held-out conditions each have a start of
their own, from other seeds (their physical judge: `advrl.attack.robust`).

`EotProblem.loss` is the one conditions pass (`advrl.attack.closed_loop`) over K conditions, the
nominal attack's own at K = 1: its loss and gradient are those of the mean of K single-condition
passes (tested).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from advrl.attack.closed_loop import ConditionRun, closed_loop_loss, rendered_placement, surrogate_placement
from advrl.attack.problem import IterationRecord, OnNominal
from advrl.attack.scenario import InfeasibleScenario, make_target, policy_actor
from advrl.config.schema import ConfigError
from advrl.envs.conditions import NOMINAL, Condition, ConditionSampler, StartVariant, moved_phi
from advrl.envs.road import PHI_MIN_PIXELS, car_points, phi_on_road, phi_pixels_in_view, phi_under_car
from advrl.envs.window import EpisodeEnded, EpisodeWindow
from advrl.eval.window_rollout import rollout_window
from advrl.utils.device import torch_threads

log = logging.getLogger(__name__)

MAX_DRAWS = 200       # tries for a condition (or a start) the world allows before giving up
# stream tags of the conditions' seeds: np.random.default_rng([seed, tag, ...])
POOL, VALIDATION, ITERATION, HELD_OUT = 0, 1, 2, 3


# --- starts ------------------------------------------------------------------------------------
@dataclass
class BuiltStart:
    """A start variant ready to roll out: its window (the simulator there) and its own target."""

    variant: StartVariant
    window: EpisodeWindow
    trajectory: np.ndarray        # (T + 1, 3) the target manoeuvre's poses from this start
    pose: np.ndarray              # (3,) where it ends
    benign_pose: np.ndarray       # (3,) where the benign policy ends from this start, no patch (env.renderer)
    _car_points: np.ndarray | None = field(default=None, init=False, repr=False)

    def car_points(self) -> np.ndarray:
        """(N, 2) the car's hull and wheel vertices at the window's start (read once, after a reset)."""
        if self._car_points is None:
            self.window.reset()
            self._car_points = car_points(self.window.base)
        return self._car_points

    def close(self) -> None:
        self.window.close()


class StartInfeasible(RuntimeError):
    """This start has no window or no target (the episode ends, no manoeuvre leaves the road)."""


def build_start(setup, variant: StartVariant, renderer: str | None = None) -> BuiltStart:
    """The window at `variant`'s start (drawn by `renderer`, default env.renderer) and the target
    manoeuvre made from there by the scenario's code (`make_target`, on env.renderer, at one torch
    thread as the scenario finder). The nominal start is the scenario's own window and target."""
    scn, cfg = setup.scenario, setup.cfg
    if variant.nominal:
        return BuiltStart(variant, setup.window(renderer), np.asarray(setup.target.trajectory, np.float64),
                          np.asarray(setup.target.pose, np.float64), np.asarray(scn.benign_poses[-1], np.float64))
    eot = cfg.attack.eot
    actions = variant.start_actions(scn, eot.start_noise, eot.noise_decisions(cfg.env.action_repeat))
    window = None
    try:
        with torch_threads(1):
            # one simulator for the benign rollout, the target manoeuvre and the condition's own
            # rollouts: each starts from the window's snapshot, as a fresh replay would
            window = EpisodeWindow(scn.seed, actions, cfg.env)
            benign = rollout_window(window, setup.policy, scn.T)
            if benign.ended is not None:  # (the time limit, say, for a start moved later): no window here
                raise StartInfeasible(f"start {variant}: the benign episode ends inside the window "
                                      f"({benign.end_reason}, decision {benign.ended} of T={scn.T})")
            moved = dataclasses.replace(scn, start=len(actions), start_actions=actions, benign_actions=benign.actions,
                                        benign_poses=benign.poses[:, :3])
            tgt = make_target(moved, cfg.env, style=cfg.scenario.target, gas=cfg.scenario.target_gas,
                              actor=policy_actor(setup.policy), window=window,
                              separation=cfg.scenario.target_separation)
    except (EpisodeEnded, InfeasibleScenario, StartInfeasible) as e:
        if window is not None:
            window.close()
        raise StartInfeasible(str(e)) from None
    if renderer is not None:
        window.use_renderer(renderer)
    window.reset()
    return BuiltStart(variant, window, np.asarray(tgt.trajectory, np.float64), np.asarray(tgt.pose, np.float64),
                      np.asarray(benign.poses[-1, :3], np.float64))


def allowed_placement(start: BuiltStart, phi: np.ndarray) -> bool:
    """Phi lies beside the road and not under the car at this start (`phi_under_car` on the
    car's place at the start, read once per start)."""
    return not phi_on_road(start.window.base, phi) and not phi_under_car(None, phi, start.car_points())


def draw_allowed(sampler: ConditionSampler, rng: np.random.Generator, start: BuiltStart,
                 phi0: np.ndarray) -> Condition:
    """A condition at `start` whose Phi the world allows (drawn again until it is)."""
    for _ in range(MAX_DRAWS):
        c = sampler.condition(rng, start.variant)
        if allowed_placement(start, c.phi(phi0)):
            return c
    raise StartInfeasible(f"no placement within attack.eot's ranges lies beside the road at start {start.variant}")


def iteration_draws(sampler: ConditionSampler, starts: Sequence[BuiltStart], samples: int, seed: int, it: int,
                    phi0: np.ndarray) -> list[tuple[int, Condition]]:
    """Iteration `it`'s K = `samples` conditions as (pool index, condition): each at another start
    of the pool (drawn without replacement: a start is one simulator, which a condition steps
    through the window), seeded by (seed, ITERATION, it): the closed loop's and the unrolled
    model's EOT draw the same (`pool_conditions`)."""
    if samples > len(starts):
        raise ValueError(f"{samples} conditions need as many starts; the pool has {len(starts)}")
    return pool_conditions(sampler, starts, samples, np.random.default_rng([int(seed), ITERATION, int(it)]), phi0)


def pool_conditions(sampler: ConditionSampler, starts: Sequence[BuiltStart], samples: int, rng: np.random.Generator,
                    phi0: np.ndarray) -> list[tuple[int, Condition]]:
    """`samples` conditions as (pool index, condition) at as many different starts of the pool,
    drawn with `rng`, each with a placement and an appearance the world allows; with the sampler's
    attack.eot.nominal the first is the nominal condition at the pool's nominal start (index 0,
    `start_pool`), the rest drawn from the other starts."""
    if sampler.eot.nominal:
        drawn = rng.choice(len(starts) - 1, size=samples - 1, replace=False) + 1
        return [(0, NOMINAL)] + [(int(i), draw_allowed(sampler, rng, starts[int(i)], phi0)) for i in drawn]
    return [(int(i), draw_allowed(sampler, rng, starts[int(i)], phi0))
            for i in rng.choice(len(starts), size=samples, replace=False)]


def draw_conditions(setup, n: int, seed: int, tag: int, renderer: str | None = None,
                    nominal_first: bool = False, keep: bool = True):
    """`n` conditions, each with a start of its own, seeded by (seed, tag): yields (condition,
    built start). With ``nominal_first`` the first is the nominal condition. With ``keep=False``
    each start's window is closed once the caller moves on (for long held-out sets)."""
    rng = np.random.default_rng([int(seed), int(tag)])
    sampler = ConditionSampler(setup.cfg.attack.eot)
    phi0 = setup.scenario.phi
    made = 0
    if nominal_first and n > 0:
        start = build_start(setup, StartVariant(), renderer)
        made += 1
        yield NOMINAL, start
        if not keep:
            start.close()
    # the budget is on draws the world refuses, not on all of them: a large set the world allows
    # is built whatever its size (as start_pool's)
    left_out = 0
    while made < n:
        if left_out > MAX_DRAWS:
            raise ConfigError(f"only {made} of {n} conditions could be built within attack.eot's ranges "
                              f"({left_out} draws left out): ask for fewer (attack.eot.validation, "
                              f"eval.robust.conditions) or narrow the ranges")
        try:
            start = build_start(setup, sampler.start(rng), renderer)
        except StartInfeasible as e:
            log.info("condition start left out: %s", e)
            left_out += 1
            continue
        try:
            cond = draw_allowed(sampler, rng, start, phi0)
        except StartInfeasible:
            start.close()
            left_out += 1
            continue
        made += 1
        yield cond, start
        if not keep:
            start.close()


# --- the loss over conditions ------------------------------------------------------------------
def condition_run(cond: Condition, start: BuiltStart, phi0: np.ndarray, patch_hw, device) -> ConditionRun:
    """`cond` at `start`, placed for a patch of `patch_hw`: Phi moved from the nominal `phi0`, the
    start's own target path."""
    phi = cond.phi(phi0)
    return ConditionRun(cond, start.window, torch.as_tensor(phi, dtype=torch.float32, device=device),
                        rendered_placement(phi, patch_hw), surrogate_placement(phi, patch_hw),
                        torch.as_tensor(start.trajectory, dtype=torch.float32, device=device), start=start)


@dataclass
class EotProblem(OnNominal):
    """The attack over conditions (a `advrl.attack.problem.Problem`): `base` holds the networks
    and the window's settings; each
    iteration draws `samples` conditions from the start pool (`starts`) with fresh placement and
    appearance, seeded by (`seed`, the iteration)."""

    base: object                  # advrl.attack.optimise.AttackProblem (the nominal one)
    starts: list[BuiltStart]
    sampler: ConditionSampler
    samples: int
    seed: int
    phi0: np.ndarray              # (4, 2) float64 the nominal Phi
    workers: object = None        # advrl.attack.eot_workers.SimulatorWorkers holding `starts`, or None: pass 1 here

    def conditions(self, it: int, patch_hw: tuple[int, int]) -> list[ConditionRun]:
        """Iteration `it`'s K conditions (`iteration_draws`)."""
        return [condition_run(cond, self.starts[i], self.phi0, patch_hw, self.base.device)
                for i, cond in iteration_draws(self.sampler, self.starts, self.samples, self.seed, it, self.phi0)]

    def loss(self, patch: torch.Tensor, it: int) -> tuple[torch.Tensor, IterationRecord]:
        """The mean over iteration `it`'s K conditions of the state objective: the one conditions
        pass (`advrl.attack.closed_loop.closed_loop_loss`), pass 1 in the worker processes when
        there are some."""
        runs = self.conditions(it, tuple(patch.shape[-2:]))
        if self.workers is None:
            return closed_loop_loss(self.base, patch, runs)
        return closed_loop_loss(self.base, patch, runs,
                                lambda p, x, r: self.workers.simulate(p, x, r, self.starts, self.phi0))

    def close(self) -> None:
        for s in self.starts:
            s.close()


def start_pool(setup, n: int, seed: int) -> list[BuiltStart]:
    """The training conditions' starts: the nominal one and n - 1 drawn, seeded by (seed, POOL).
    A drawn start the world does not allow is left out and another drawn, until `MAX_DRAWS` were
    left out: then one `ConfigError` line naming attack.eot.starts and how many starts were built."""
    e = setup.cfg.attack.eot
    rng = np.random.default_rng([int(seed), POOL])
    sampler = ConditionSampler(e)
    pool = [build_start(setup, StartVariant())]
    left_out = 0
    try:
        while len(pool) < n:
            if left_out >= MAX_DRAWS:
                s = setup.cfg.scenario
                raise ConfigError(f"attack.eot.starts={n} (with attack.eot.samples={e.samples}): only {len(pool)} "
                                  f"starts of scenario {s.kind} seed {s.seed} could be built ({left_out} drawn within "
                                  f"attack.eot.start_shift={e.start_shift} and attack.eot.start_noise={e.start_noise:g} "
                                  f"were left out: the episode ended, no manoeuvre left the road, or Phi lay under "
                                  f"the car): allowed attack.eot.starts <= {len(pool)}, and attack.eot.samples <= "
                                  f"attack.eot.starts")
            try:
                start = build_start(setup, sampler.start(rng))
            except StartInfeasible as why:
                left_out += 1
                log.info("training start left out: %s", why)
                continue
            # the nominal Phi must be allowed there (beside the road, not under the car at the start):
            # then the placements around it can be drawn at every iteration
            if not allowed_placement(start, setup.scenario.phi):
                left_out += 1
                log.info("training start left out: Phi lies under the car at start %s", start.variant)
                start.close()
                continue
            pool.append(start)
    except BaseException:
        for start in pool:
            start.close()
        raise
    return pool


ROAD_SHARE = 0.5   # the most of the placement range that may touch the road (such draws are drawn again)
RANGE_PROBES = 200  # placement draws the range check tries


def check_eot_ranges(setup) -> None:
    """attack.eot's ranges against the world, before any optimisation (one `ConfigError` line):
    refused when more than `ROAD_SHARE` of the placements they allow touch the road or its kerbs
    (those draws are drawn again: with most of the range on the road the conditions would not be
    the ones asked for), or when a corner of the range leaves Phi out of view for the whole window
    (along the benign rollout)."""
    e, scn = setup.cfg.attack.eot, setup.scenario
    window = setup.window()
    try:
        benign = rollout_window(window, setup.policy, scn.T)
        window.reset()
        rng = np.random.default_rng(0)
        sampler = ConditionSampler(e)
        on_road = np.mean([phi_on_road(window.base, sampler.condition(rng, StartVariant()).phi(scn.phi))
                           for _ in range(RANGE_PROBES)])
    finally:
        window.close()
    ranges = (f"attack.eot.along={e.along:g}, attack.eot.across={e.across:g}, "
              f"attack.eot.rotation={e.rotation:g}")
    if on_road > ROAD_SHARE:
        raise ConfigError(f"{ranges}: {on_road:.0%} of the placements they allow put Phi on the road or its kerbs "
                          f"(allowed at most {ROAD_SHARE:.0%}): narrow the ranges")
    poses, times = benign.poses[:, :3], benign.poses[:, 3]
    for da in (-e.along, e.along):
        for dc in (-e.across, e.across):
            for rot in (-e.rotation, e.rotation):
                if (phi_pixels_in_view(moved_phi(scn.phi, da, dc, rot), poses, times) < PHI_MIN_PIXELS).all():
                    raise ConfigError(f"{ranges}: Phi moved by ({da:g}, {dc:g}) and rotated {rot:g} degrees is out of "
                                      f"view for the whole window: narrow the ranges")
