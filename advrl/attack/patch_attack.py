"""The physical patch attack on one scenario: what `task=attack` runs, usable from Python.

From objects (the policy, the world model and the scenario; every other setting the CLI's default,
or `config`'s):

    import advrl

    cfg = advrl.compose("+experiment=straight")
    policy, world = advrl.load_policy(cfg), advrl.load_world_model(cfg)
    scenario = advrl.find_scenario("straight", 2, cfg, policy=policy)       # (Scenario, Target)
    with advrl.PhysicalPatchAttack(policy, world, scenario, eps=0.9, iterations=50) as attack:
        result = attack.generate()             # the patch returned (judged in the world) and its run
        metrics = attack.save("runs/straight")  # evaluated: metrics.json, the figures, tb/

or from a config, as the CLI runs it: ``PhysicalPatchAttack.from_config(cfg)`` (or
``PhysicalPatchAttack(cfg)``). Nothing is written unless asked: `save(run_dir)` writes the run
directory, and the scenario cache lies in `scenario.cache_dir` (default: the user's cache).
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from advrl.attack.digital import (
    NOT_ON_THE_GROUND,
    DigitalProblem,
    check_digital_patches,
    digital_judge,
    digital_patches,
    evaluate_digital,
)
from advrl.attack.ensemble import EnsembleResult, ensemble_record, ensemble_timing, generate_ensemble
from advrl.attack.eot import VALIDATION, EotProblem, check_eot_ranges, draw_conditions, start_pool
from advrl.attack.optimise import AttackState, EarlyStop, LossProblem, imagination_loss, optimise_patch
from advrl.attack.problem import Problem
from advrl.attack.report import PatchEvaluation, attack_metrics, evaluate_patch, write_outputs
from advrl.attack.robust import conditions_judge
from advrl.attack.scenario import Scenario, Target
from advrl.attack.search import search_patch, search_record, setup_problem
from advrl.attack.setup import (
    JUDGED,
    build_attack,
    input_digests,
    object_digests,
    selected_by,
    setup_from_objects,
)
from advrl.attack.state import NOT_THE_OPTIMISATION
from advrl.attack.unrolled import model_judge, unrolled_problem
from advrl.config.schema import SECONDS_KEYS, AttackConfig, Config, ConfigError
from advrl.envs.conditions import ConditionSampler
from advrl.envs.ground_patch import GroundPatchError
from advrl.eval.patch_eval import world_judge
from advrl.io.digest import config_digest, job_digest
from advrl.utils.device import resolve_device, torch_threads


@dataclass
class AttackResult:
    patch: torch.Tensor        # (1, 1, h, w) the patch returned (attack.select), normalised gray
    iteration: int             # the iteration it comes from
    state: AttackState         # the optimisation's state: losses, checks, the best patch by loss
    seconds: float             # of optimisation in this call
    iterations_run: int        # in this call (a resumed state ran only the rest)
    # per iteration of this call: (iteration, its `IterationRecord`, the patch every attack.log_every
    # iterations, else None): what `save` writes to TensorBoard
    history: list = field(default_factory=list, repr=False)
    # attack.mode=ensemble: the `EnsembleResult` (every member's run, which won; advrl/attack/ensemble.py)
    ensemble: EnsembleResult | None = field(default=None, repr=False)


class PhysicalPatchAttack:
    """Alg. 1 (or the unrolled model, or the search) on one scenario, with the patch judged lying
    on the ground: `generate` optimises it, `evaluate` rolls it out in the real simulator
    (physically, by `eval.renderer`, and through the composite), `metrics` is metrics.json and
    `save(run_dir)` writes what the CLI writes.

    Two forms:

    - ``PhysicalPatchAttack(policy, world_model, scenario, eps=0.9, iterations=50, ...)``: the
      policy (a `torch.nn.Module` with ``act``, `advrl.policy.custom.DrivingPolicy`), the world
      model (`advrl.load_world_model`; None with ``mode="search"``, which needs none) and the
      scenario ((Scenario, Target), `advrl.find_scenario`) as objects; the policy and the world
      model are frozen and put in eval mode, as the loaders' are. Keywords set the config: any
      attack.* key by its name (``eps``, ``iterations``, ``lr``, ``patch_hw``, ``mode``, ...), a
      top-level key (``seed``, ``torch_threads``, ``device``) or a group as a dict
      (``eval={"margin": False, "robust": {"conditions": 0}}``); the rest comes from `config`
      (default: `advrl.compose()`, the CLI's defaults). attack.T is the scenario's.
    - ``PhysicalPatchAttack(cfg)`` / ``PhysicalPatchAttack.from_config(cfg)``: what `cfg`
      (`advrl.compose(...)`) names, loaded and found as `task=attack` does (keywords as above).

    Building it checks that Phi is seen during the benign window and lies beside the road:
    `InfeasibleScenario` when the track has no such window, `ConfigError` (one line) otherwise.
    """

    from_objects = False  # built from (policy, world_model, scenario) objects rather than a config

    def __init__(self, policy, world_model=None, scenario=None, *, config: Config | None = None,
                 device: torch.device | str | None = None, **settings):
        if isinstance(policy, Config) and isinstance(world_model, (torch.device, str)) and scenario is None:
            device, world_model = world_model, None  # PhysicalPatchAttack(cfg, device), positionally
        if isinstance(policy, Config):
            if world_model is not None or scenario is not None or config is not None:
                raise ConfigError("PhysicalPatchAttack(cfg) takes a config alone: the policy, world model and "
                                  "scenario come from it (or pass them as objects: PhysicalPatchAttack(policy, "
                                  "world_model, scenario, config=cfg))")
            cfg = with_settings(policy, settings)
            self.cfg, self.from_objects = cfg, False
            with torch_threads(cfg.torch_threads):
                self.setup = build_attack(cfg, None if device is None else torch.device(device))
                self._build()
            return
        if isinstance(policy, (Mapping, str, Path)) or type(policy).__name__ == "DictConfig":
            raise ConfigError(f"PhysicalPatchAttack got a {type(policy).__name__}: it takes a Config "
                              f"(advrl.compose(\"+experiment=straight\", ...)) or (policy, world_model, scenario) "
                              f"objects")
        if scenario is None:
            raise ConfigError("PhysicalPatchAttack(policy, world_model, scenario): the world model and the scenario "
                              "are needed too (advrl.load_world_model(cfg), advrl.find_scenario(kind, seed, cfg); "
                              "attack.mode=search needs no world model: PhysicalPatchAttack(policy, None, scenario, "
                              "mode='search'))")
        if not (isinstance(scenario, tuple) and len(scenario) == 2):
            raise ConfigError(f"scenario: a {type(scenario).__name__}, not the (Scenario, Target) pair that "
                              f"advrl.find_scenario(kind, seed, cfg) returns")
        scn, tgt = scenario
        if not isinstance(scn, Scenario) or not isinstance(tgt, Target):
            raise ConfigError(f"scenario: ({type(scn).__name__}, {type(tgt).__name__}), not the (Scenario, Target) "
                              f"pair that advrl.find_scenario(kind, seed, cfg) returns")
        if config is None:
            from advrl.api import compose

            config = compose()
        cfg = objects_config(config, policy, scn, settings)
        if world_model is None and cfg.attack.mode != "search":
            raise ConfigError(f"PhysicalPatchAttack(policy, None, scenario): attack.mode={cfg.attack.mode} needs the "
                              f"world model (advrl.load_world_model(cfg)); attack.mode=search needs none")
        if cfg.attack.eot.workers > 1:
            raise ConfigError(f"attack.eot.workers={cfg.attack.eot.workers}: the simulator workers build the attack "
                              f"from its config, which cannot hold a policy, world model or scenario given as "
                              f"objects: use attack.eot.workers=1 (the same numbers), or "
                              f"PhysicalPatchAttack.from_config(cfg)")
        if device is None:
            first = next(iter(policy.parameters()), None) if isinstance(policy, torch.nn.Module) else None
            device = first.device if first is not None else resolve_device(cfg.device)
        self.cfg, self.from_objects = cfg, True
        with torch_threads(cfg.torch_threads):
            self.setup = setup_from_objects(cfg, policy, world_model, scn, tgt, torch.device(device))
            self._build()

    @classmethod
    def from_config(cls, cfg: Config, device: torch.device | str | None = None, **settings) -> PhysicalPatchAttack:
        """The attack `cfg` names (`advrl.compose(...)`), built as `task=attack` builds it."""
        if not isinstance(cfg, Config):
            raise ConfigError(f"PhysicalPatchAttack.from_config got a {type(cfg).__name__}: it takes a Config "
                              f"(advrl.compose(...))")
        return cls(cfg, device=device, **settings)

    def _build(self) -> None:
        cfg, setup = self.cfg, self.setup
        scn, tgt = setup.scenario, setup.target
        # what a result depends on: the config and these files (metrics.json and finished.json hold both)
        self.inputs = object_digests(setup) if self.from_objects else input_digests(cfg, setup.cache)
        self.digest = job_digest(config_digest(cfg.as_dict()), self.inputs)
        self.state_digest = job_digest(config_digest(cfg.as_dict(), leave_out=NOT_THE_OPTIMISATION), self.inputs)
        self.starts, self.validation, self.workers = [], [], None
        self.window = setup.window()  # the simulator in the loop (env.renderer)
        self.world_window = None
        try:
            setup.check_placement(self.window)
            self.world_window = setup.window(cfg.eval.renderer)  # the world the patch is judged in
            eot = cfg.attack.eot
            if eot.on:  # the conditions: the training starts, and the validation set the patch is chosen on
                check_eot_ranges(setup)
                self.starts = start_pool(setup, eot.starts, cfg.seed)
                if eot.workers > 1:  # pass 1's simulators stepped by worker processes holding the same starts
                    from advrl.attack.eot_workers import SimulatorWorkers, worker_processes

                    workers = worker_processes(eot.workers, eot.samples)  # at most one per condition and core
                    if workers > 1:
                        with _workers_started_without_main(cfg):
                            self.workers = SimulatorWorkers(cfg, [s.variant for s in self.starts], workers)
                if selected_by(cfg.attack) in JUDGED:
                    self.validation = list(draw_conditions(setup, eot.validation, cfg.seed, VALIDATION,
                                                           renderer=cfg.eval.renderer, nominal_first=True))
            if selected_by(cfg.attack) == "model":  # the validation rows in the unrolled model: no simulator
                judge = model_judge(self.problem, self.validation, tgt.pose, cfg.eval.success_radius)
            elif eot.on:
                judge = conditions_judge(setup, self.validation, cfg.eval.success_radius)
            elif cfg.attack.mode == "digital":  # its patches pasted into the observations, in eval.renderer's world
                judge = digital_judge(setup.problem(self.world_window), self.world_window, tgt.pose,
                                      cfg.eval.success_radius)
            else:
                # Phi as the scenario has it (float64): the renderer's vertex truncation sees its last digits
                judge = world_judge(self.world_window, setup.policy, scn.T, scn.phi, cfg.attack.objective,
                                    setup.target_path, tgt.pose, cfg.eval.success_radius, setup.target_frame,
                                    setup.world, benign_path=setup.benign_path)
            self.plan = setup.plan(judge)
        except BaseException:
            self.close()
            raise
        self._evaluated: tuple[int, torch.Tensor, PatchEvaluation] | None = None
        self.result: AttackResult | None = None

    def problem(self) -> Problem:
        """The problem the optimiser minimises (attack.mode's method): Alg. 1's on the nominal
        window (`AttackProblem`), with attack.eot its mean over the conditions (`EotProblem`), or the
        unrolled model's: through the differentiable renderer (`UnrolledProblem`, its map and
        renderer built at the first call; with attack.eot `UnrolledEotProblem`, the conditions rows
        of its batch) or with attack.imagination=vae the world model's frames (`imagination_loss`)."""
        p, a = self.setup.problem(self.window), self.cfg.attack
        eot = a.eot
        if a.mode == "imagination" and a.imagination == "vae":
            return LossProblem(p, imagination_loss, a.mode)
        if a.mode == "imagination":
            if getattr(self, "_unrolled", None) is None:  # with attack.eot its conditions, rows of one batch
                # the model judge's validation starts: their paths in the map's box too
                judged = [start for _, start in self.validation] if selected_by(a) == "model" else ()
                self._unrolled = unrolled_problem(self.setup, p, self.starts, judged)
            return dataclasses.replace(self._unrolled, base=p)
        if a.mode == "digital":  # a patch per decision (advrl/attack/digital.py)
            return DigitalProblem(p)
        if not eot.on:
            return p
        return EotProblem(base=p, starts=self.starts, sampler=ConditionSampler(eot), samples=eot.samples,
                          seed=self.cfg.seed, phi0=self.setup.scenario.phi, workers=self.workers)

    def fresh_state(self) -> AttackState:
        p0 = self.setup.initial_patch()
        if self.cfg.attack.mode == "digital":  # the physical start at every decision
            p0 = digital_patches(p0, self.setup.scenario.T)
        return AttackState(iteration=0, patch=p0, best_patch=p0.clone(), best_loss=float("inf"), best_iteration=-1)

    def generate(self, state: AttackState | None = None, on_iteration=None, save=None,
                 progress: bool = True) -> AttackResult:
        """Optimise the patch for attack.iterations, or until attack.stop says (from `state` when
        given: a resumed run; it must be this config's, `ConfigError` otherwise); `on_iteration(it,
        record, patch)` after every iteration, `save(state)` every attack.save_every and where it
        stops. Runs at `torch_threads` (the last bits of the numbers depend on it). attack.mode=ensemble:
        `state` and what `save` gets are an `EnsembleState` (every member's; advrl/attack/ensemble.py)."""
        a, plan = self.cfg.attack, self.plan
        if a.mode == "ensemble":  # its members in turn, each as its own mode runs (advrl/attack/ensemble.py)
            with torch_threads(self.cfg.torch_threads):
                r = generate_ensemble(self, state, on_iteration, save, progress)
            self.result = AttackResult(r.patch, r.iteration, r.state, r.seconds, r.iterations_run, r.history, r)
            return self.result
        state = self.fresh_state() if state is None else self._checked_state(state)
        start, history = state.iteration, []

        def record(it, rec, patch) -> None:
            history.append((it, rec, patch.detach().cpu().clone() if it % a.log_every == 0 else None))
            if on_iteration is not None:
                on_iteration(it, rec, patch)

        with torch_threads(self.cfg.torch_threads):
            if a.mode == "search":  # gradient-free, in the simulator (advrl/attack/search.py)
                search = setup_problem(self.setup, self.starts)
                try:
                    state, seconds = search_patch(search, state, plan.selection, early_stop(self.cfg), record,
                                                  save=save, save_every=a.save_every, progress=progress)
                finally:
                    search.close()
            else:
                state, seconds = optimise_patch(self.problem(), a.iterations, plan.lr, state,
                                                record, save=save, save_every=a.save_every,
                                                backtracking=plan.backtracking, restarts=plan.restarts,
                                                selection=plan.selection, stop=early_stop(self.cfg),
                                                progress=progress)
        patch, iteration = state.returned_patch()
        self.result = AttackResult(patch, iteration, state, seconds, state.iteration - start, history)
        return self.result

    def _checked_state(self, state: AttackState) -> AttackState:
        """`state` when this attack can continue it; one `ConfigError` line naming what differs otherwise."""
        a = self.cfg.attack
        if not isinstance(state, AttackState):
            raise ConfigError(f"generate(state=...) got a {type(state).__name__}, not an AttackState (a result's "
                              f".state, or advrl.attack.state.load_state)")
        want = (self.setup.scenario.T if a.mode == "digital" else 1, 1, *a.patch_hw)
        for name in ("patch", "best_patch"):
            value = getattr(state, name)
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else None
            if shape != want:
                raise ConfigError(f"generate(state=...): the state's {name} has shape {shape}, this attack's is {want} "
                                  f"(attack.patch_hw={list(a.patch_hw)}): the state of another config")
            if not torch.isfinite(value).all() or float(value.abs().max()) > a.eps + 1e-6:
                raise ConfigError(f"generate(state=...): the state's {name} is not finite within attack.eps={a.eps} "
                                  f"(it reaches {float(value.abs().max()):.4g}): the state of another config")
        limit = self.plan.schedule["iterations"]  # attack.iterations, or the search's steps
        if not 0 <= state.iteration <= limit:
            budget = f"the search's {limit} steps (attack.queries={a.queries})" if a.mode == "search" else \
                f"attack.iterations={a.iterations}"
            raise ConfigError(f"generate(state=...): the state is at iteration {state.iteration}, past {budget}: "
                              f"the state of another config")
        return state

    def evaluate(self, patch) -> PatchEvaluation:
        """`patch` ((1, 1, h, w) or (h, w), normalised gray within attack.eps) in the real simulator
        against the benign policy and random patches (at `torch_threads`); another shape or a value
        that is not finite within the eps box is one `GroundPatchError` line."""
        if self.cfg.attack.mode == "digital":  # (T, 1, h, w): a patch per decision, in the observations
            patches = torch.as_tensor(patch).detach().to(self.setup.device, torch.float32)
            try:
                check_digital_patches(patches, self.setup.scenario.T, self.cfg.attack.eps)
            except ValueError as e:
                raise GroundPatchError(str(e)) from None
            with torch_threads(self.cfg.torch_threads):
                return evaluate_digital(self.setup, self.window, self.world_window, patches)
        patch = self._checked_patch(patch)
        with torch_threads(self.cfg.torch_threads):
            return evaluate_patch(self.setup, self.window, self.world_window, patch)

    def _checked_patch(self, patch) -> torch.Tensor:
        a = self.cfg.attack
        if not isinstance(patch, (torch.Tensor, np.ndarray)):
            raise GroundPatchError(f"patch: a {type(patch).__name__}, not a tensor or array of shape "
                                   f"{tuple(a.patch_hw)}")
        p = torch.as_tensor(patch).detach()
        if tuple(p.shape) not in ((1, 1, *a.patch_hw), tuple(a.patch_hw)):
            raise GroundPatchError(f"patch has shape {tuple(p.shape)}: this attack's is (1, 1, {a.patch_hw[0]}, "
                                   f"{a.patch_hw[1]}) or ({a.patch_hw[0]}, {a.patch_hw[1]}) (attack.patch_hw)")
        p = p.to(self.setup.device, torch.float32).reshape(1, 1, *a.patch_hw)
        if not torch.isfinite(p).all():
            raise GroundPatchError(f"patch holds {int((~torch.isfinite(p)).sum())} values that are not finite (NaN "
                                   f"or inf): a patch is normalised gray within +-attack.eps={a.eps}")
        if float(p.abs().max()) > a.eps + 1e-5:
            raise GroundPatchError(f"patch reaches {float(p.abs().max()):.4g}, beyond attack.eps={a.eps}: a patch is "
                                   f"normalised gray within +-{a.eps}")
        return p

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
        m = attack_metrics(self.setup, self.plan, result.state, evaluation, result.iteration, self.inputs,
                           self.digest, timing)
        if self.from_objects:  # no files: what was attacked, by its class
            m["policy_checkpoint"] = f"object:{type(self.setup.policy).__qualname__}"
            m["world_model"] = f"object:{type(self.setup.world).__qualname__}"
        if self.cfg.attack.mode == "digital":  # the upper bound: judged with its patches in the observations
            m["digital"] = {"patches": int(result.patch.shape[0]), "judged": NOT_ON_THE_GROUND}
        if self.cfg.attack.mode == "ensemble":  # each member's best judged patch, and which one was returned
            m["ensemble"] = ensemble_record(self.cfg.attack, result.ensemble)
            m["timing"].update(ensemble_timing(result.ensemble))
        if self.cfg.attack.mode == "search":  # its budget and what it spent; it used no world model
            m["search"], m["world_model"] = search_record(self.cfg.attack, st), None
        return m

    def save(self, run_dir: str | Path, result: AttackResult | None = None,
             evaluation: PatchEvaluation | None = None) -> dict:
        """Write `result` (default: the last `generate`'s) into `run_dir` as the CLI writes an
        attack run (`write_run`: metrics.json, the patch, the figures, TensorBoard); an attack
        built from a config adds its config.yaml (as task=attack: what `task=robustness
        robustness.run_dir=<run_dir>` rebuilds the attack from; an attack on objects has none, its
        config cannot load them). `evaluation`: `result.patch`'s (default: evaluated here, once).
        Returns the metrics."""
        from omegaconf import OmegaConf

        from advrl.io import atomic_write_text

        result = result or self.result
        if result is None:
            raise ConfigError("save(run_dir): nothing to save yet: call generate() first (or pass its result)")
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        metrics = self.write_run(run_dir, result, evaluation)
        if not self.from_objects:
            config = OmegaConf.structured(dataclasses.replace(self.cfg, task="attack"))
            atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(config))
        return metrics

    def write_run(self, run_dir: Path, result: AttackResult, evaluation: PatchEvaluation | None = None,
                  writer=None) -> dict:
        """An attack run's outputs, what `task=attack` and `save` write: patch.npy, the figures,
        attack.gif, TensorBoard under logger.subdir (`writer` when it already holds the
        iterations, as the CLI's does; else a new one with `result.history`'s) and, last,
        metrics.json (`advrl.attack.report.write_outputs`). Returns the metrics."""
        from advrl.eval.tensorboard import attack_writer, iteration_logger

        if evaluation is None:
            evaluation = self._evaluation(result)
        metrics = self.metrics(result, evaluation)
        if writer is None:
            writer = attack_writer(self.cfg.logger, run_dir)
            log = iteration_logger(writer, self.cfg.attack.log_every)
            for it, rec, patch in result.history if log is not None else ():
                log(it, rec, patch)
        write_outputs(run_dir, self.setup, result.patch, evaluation, metrics, writer, result.state.iteration)
        return metrics

    def _evaluation(self, result: AttackResult) -> PatchEvaluation:
        """`result.patch` evaluated, once per patch."""
        cached = self._evaluated
        if cached is None or cached[0] != id(result) or not torch.equal(cached[1], result.patch):
            self._evaluated = (id(result), result.patch.clone(), self.evaluate(result.patch))
        return self._evaluated[2]

    def close(self) -> None:
        if self.workers is not None:
            self.workers.close()
        for window in (self.window, self.world_window):
            if window is not None:
                window.close()
        for _, start in self.validation:
            start.close()
        for start in self.starts:
            start.close()

    def __enter__(self) -> PhysicalPatchAttack:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def with_settings(cfg: Config, settings: dict) -> Config:
    """`cfg` with keyword settings: an attack.* key by its name (``eps=0.5``), a top-level key
    (``seed=3``) or a group as a dict (``eval={"margin": False}``); each checked by its schema,
    one `ConfigError` line naming an unknown key or a bad value."""
    if not settings:
        return cfg
    top = {f.name for f in dataclasses.fields(Config)}
    attack = {f.name for f in dataclasses.fields(AttackConfig)}
    changes, attack_changes = {}, {}
    for key, value in settings.items():
        if key in top:  # (``resume`` is the top-level key; attack.resume is attack={"resume": ...})
            changes[key] = value
        elif key in attack:
            attack_changes[key] = value
        else:
            raise ConfigError(f"{key}={value!r} is not a setting: allowed an attack.* key ({', '.join(sorted(attack))})"
                              f" or a top-level key ({', '.join(sorted(top))})")
    if attack_changes:
        group = changes.get("attack", {})
        if not isinstance(group, Mapping):
            raise ConfigError(f"attack={group!r} with attack keys ({', '.join(attack_changes)}): give attack.* keys as "
                              f"keywords or in one dict")
        changes["attack"] = {**group, **attack_changes}
    return _replaced(cfg, changes, "")


def _replaced(obj, changes: Mapping, prefix: str):
    """The dataclass `obj` with `changes` (nested dicts for nested dataclasses), re-checked."""
    names = {f.name for f in dataclasses.fields(obj)}
    new = {}
    for key, value in changes.items():
        if key not in names:
            raise ConfigError(f"{prefix}{key} is not a config key: allowed {', '.join(sorted(names))}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            value = _replaced(current, value, f"{prefix}{key}.")
        elif dataclasses.is_dataclass(current) and not isinstance(value, type(current)):
            raise ConfigError(f"{prefix}{key}={value!r}: allowed a dict of its keys or a {type(current).__name__}")
        new[key] = value
    for key in list(new):  # a time given in seconds replaces the decisions the validated config resolved
        decisions_key = SECONDS_KEYS.get(f"{prefix}{key}", "").rpartition(".")[2]
        if decisions_key and new[key] is not None and decisions_key not in changes:
            new[decisions_key] = None
    return dataclasses.replace(obj, **new)


def objects_config(config: Config, policy, scn: Scenario, settings: dict) -> Config:
    """The config of an attack on objects: `config` with `settings`, task=attack, the scenario's
    kind, seed and T, and policy=custom without a target: the config cannot load the policy given
    (metrics.json names it by its class), so nothing rebuilds the attack from it with another."""
    if not isinstance(config, Config):
        raise ConfigError(f"config: a {type(config).__name__}, not a Config (advrl.compose(...))")
    T = settings.get("T", scn.T)
    if T != scn.T:
        raise ConfigError(f"T={T!r} differs from the scenario's T={scn.T}: the scenario's window is T decisions "
                          f"(find one with attack.T={T})")
    cfg = with_settings(config, {**settings, "T": scn.T})
    return dataclasses.replace(
        cfg, task="attack", scenario=dataclasses.replace(cfg.scenario, kind=scn.kind, seed=scn.seed),
        policy=dataclasses.replace(cfg.policy, name="custom", checkpoint=None, _target_=None, args={}))


@contextlib.contextmanager
def _workers_started_without_main(cfg: Config):
    """Spawned worker processes that do not run the caller's script again: a spawned child imports
    the parent's ``__main__`` first, which for a script without an ``if __name__ == "__main__":``
    guard builds the attack again and starts workers of its own (multiprocessing refuses, the
    worker dies). The workers need nothing of it (they build the attack from `cfg`), but a policy
    class that lives in the script (``policy._target_=__main__.MyPolicy``): then the script is
    imported and needs its guard."""
    main = sys.modules.get("__main__")
    if main is None or str(cfg.policy._target_ or "").startswith("__main__."):
        yield
        return
    saved = {k: main.__dict__[k] for k in ("__spec__", "__file__") if k in main.__dict__}
    main.__spec__ = None  # spawn's preparation data then names no main module or path to import
    main.__dict__.pop("__file__", None)
    try:
        yield
    finally:
        main.__dict__.pop("__spec__", None)
        main.__dict__.update(saved)


def early_stop(cfg: Config) -> EarlyStop | None:
    """attack.stop as the optimiser's `EarlyStop` (None when off): a check counts as a success with
    the margin when the car ends within eval.success_radius * attack.stop.margin of the target."""
    s = cfg.attack.stop
    if not s.on:
        return None
    return EarlyStop(after_success=s.after_success, within=cfg.eval.success_radius * s.margin, patience=s.patience)
