"""The physical patch attack on one scenario: what `task=attack` runs, usable from Python.

    import advrl

    cfg = advrl.compose("+experiment=straight", "attack.iterations=50")  # the CLI's config
    attack = advrl.PhysicalPatchAttack(cfg)
    result = attack.generate()                  # the patch returned (judged in the world) and its run
    metrics = attack.metrics(result, attack.evaluate(result.patch))  # what metrics.json holds
    attack.close()
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from advrl.attack.eot import (
    VALIDATION,
    ConditionSampler,
    EotProblem,
    check_eot_ranges,
    conditions_judge,
    draw_conditions,
    start_pool,
)
from advrl.attack.optimise import AttackState, EarlyStop, optimise_patch
from advrl.attack.report import PatchEvaluation, attack_metrics, evaluate_patch
from advrl.attack.setup import build_attack, input_digests, selected_by
from advrl.attack.state import NOT_THE_OPTIMISATION
from advrl.config.schema import Config
from advrl.eval.patch_eval import world_judge
from advrl.io.digest import config_digest, job_digest
from advrl.utils.device import torch_threads


@dataclass
class AttackResult:
    patch: torch.Tensor        # (1, 1, h, w) the patch returned (attack.select), normalised gray
    iteration: int             # the iteration it comes from
    state: AttackState         # the optimisation's state: losses, checks, the best patch by loss
    seconds: float             # of optimisation in this call
    iterations_run: int        # in this call (a resumed state ran only the rest)


class PhysicalPatchAttack:
    """Alg. 1 (or the unrolled model) on the scenario `cfg` names, with the patch judged lying on
    the ground: `generate` optimises it, `evaluate` rolls it out in the real simulator (physically,
    by `eval.renderer`, and through the composite), `metrics` is metrics.json.

    Building it loads the policy and the world model, finds (or reads from the cache) the scenario
    and its target, and checks that Phi is seen during the benign window and lies beside the road:
    `InfeasibleScenario` when the track has no such window, `ConfigError` otherwise.
    """

    def __init__(self, cfg: Config, device: torch.device | None = None):
        self.cfg = cfg
        with torch_threads(cfg.torch_threads):
            self._build(cfg, device)

    def _build(self, cfg: Config, device) -> None:
        self.setup = setup = build_attack(cfg, device)
        scn, tgt = setup.scenario, setup.target
        # what a result depends on: the config and these files (metrics.json and finished.json hold both)
        self.inputs = input_digests(cfg, setup.cache)
        self.digest = job_digest(config_digest(cfg.as_dict()), self.inputs)
        self.state_digest = job_digest(config_digest(cfg.as_dict(), leave_out=NOT_THE_OPTIMISATION), self.inputs)
        self.window = setup.window()  # the simulator in the loop (env.renderer)
        setup.check_placement(self.window)
        self.world_window = setup.window(cfg.eval.renderer)  # the world the patch is judged in
        self.starts, self.validation, self.workers = [], [], None
        eot = cfg.attack.eot
        if eot.on:  # the conditions: the training starts, and the validation set the patch is chosen on
            check_eot_ranges(setup)
            self.starts = start_pool(setup, eot.starts, cfg.seed)
            if eot.workers > 1:  # pass 1's simulators stepped by worker processes holding the same starts
                from advrl.attack.eot_workers import SimulatorWorkers

                self.workers = SimulatorWorkers(cfg, [s.variant for s in self.starts], eot.workers)
            if selected_by(cfg.attack) == "physical":
                self.validation = list(draw_conditions(setup, eot.validation, cfg.seed, VALIDATION,
                                                       renderer=cfg.eval.renderer, nominal_first=True))
            judge = conditions_judge(setup, self.validation, cfg.eval.success_radius)
        else:
            # Phi as the scenario has it (float64): the renderer's vertex truncation sees its last digits
            judge = world_judge(self.world_window, setup.policy, scn.T, scn.phi, cfg.attack.objective,
                                setup.target_path, tgt.pose, cfg.eval.success_radius, setup.target_frame, setup.world)
        self.plan = setup.plan(judge)

    def problem(self):
        """The problem the optimiser minimises: Eq. 5's on the nominal window, or with attack.eot
        its mean over the conditions (`EotProblem`)."""
        p, eot = self.setup.problem(self.window), self.cfg.attack.eot
        if not eot.on:
            return p
        return EotProblem(base=p, starts=self.starts, sampler=ConditionSampler(eot), samples=eot.samples,
                          seed=self.cfg.seed, phi0=self.setup.scenario.phi, workers=self.workers)

    def fresh_state(self) -> AttackState:
        p0 = self.setup.initial_patch()
        return AttackState(iteration=0, patch=p0, best_patch=p0.clone(), best_loss=float("inf"), best_iteration=-1)

    def generate(self, state: AttackState | None = None, on_iteration=None, save=None,
                 progress: bool = True) -> AttackResult:
        """Optimise the patch for attack.iterations, or until attack.stop says (from `state` when
        given: a resumed run); `on_iteration(it, record, patch)` after every iteration,
        `save(state)` every attack.save_every and where it stops. Runs at `torch_threads` (the
        last bits of the numbers depend on it)."""
        a, plan = self.cfg.attack, self.plan
        state = self.fresh_state() if state is None else state
        start = state.iteration
        with torch_threads(self.cfg.torch_threads):
            state, seconds = optimise_patch(self.problem(), a.mode, a.iterations, plan.lr, state,
                                            on_iteration, save=save, save_every=a.save_every,
                                            backtracking=plan.backtracking, restarts=plan.restarts,
                                            selection=plan.selection, stop=early_stop(self.cfg),
                                            progress=progress)
        patch, iteration = state.returned_patch()
        return AttackResult(patch, iteration, state, seconds, state.iteration - start)

    def evaluate(self, patch: torch.Tensor) -> PatchEvaluation:
        """`patch` (1, 1, h, w) in the real simulator against the benign policy and random patches
        (at `torch_threads`)."""
        with torch_threads(self.cfg.torch_threads):
            return evaluate_patch(self.setup, self.window, self.world_window, patch)

    def metrics(self, result: AttackResult, evaluation: PatchEvaluation) -> dict:
        """metrics.json of `result`, evaluated."""
        seconds, done, st = result.seconds, result.iterations_run, result.state
        first = st.first_success or {}
        timing = {"attack_s": seconds, "iterations_run": done,
                  "iterations_per_s": done / seconds if seconds > 0 else None,
                  # the first physical check that succeeded: its patch's iteration, the optimisation's
                  # seconds until then (over every session of a resumed run); None: no check did
                  "first_success_iteration": first.get("iteration"), "first_success_s": first.get("seconds"),
                  # attack.stop: why the attack ended before attack.iterations (None: it ran them all)
                  "stopped_by": st.stopped, "stopped_at": st.iteration if st.stopped else None}
        return attack_metrics(self.setup, self.plan, result.state, evaluation, result.iteration, self.inputs,
                              self.digest, timing)

    def close(self) -> None:
        if self.workers is not None:
            self.workers.close()
        self.window.close()
        self.world_window.close()
        for _, start in self.validation:
            start.close()
        for start in self.starts:
            start.close()

    def __enter__(self) -> PhysicalPatchAttack:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def early_stop(cfg: Config) -> EarlyStop | None:
    """attack.stop as the optimiser's `EarlyStop` (None when off): a check counts as a success with
    the margin when the car ends within eval.success_radius * attack.stop.margin of the target."""
    s = cfg.attack.stop
    if not s.on:
        return None
    return EarlyStop(after_success=s.after_success, within=cfg.eval.success_radius * s.margin, patience=s.patience)
