"""attack.mode=ensemble: several attack methods on the same window, the best judged patch returned.

Neither the gradient (Alg. 1) nor the search dominates: each wins on windows where the other is
stuck. So, as the evaluation literature does (AutoAttack: diverse attacks, the best per input),
the ensemble runs the methods of `attack.ensemble` (e.g. ``[closed_loop, search]``) one after the
other on the same window and keeps the best patch any of them found:

1. Each member runs as its own attack.mode runs it (`PhysicalPatchAttack.generate`: Alg. 1 or the
   unrolled model through `optimise_patch`, the search through `search_patch`), on its own budget
   (attack.iterations; the search attack.queries), with the same networks and simulators and the
   same physical judge (the attack's `Selection` judge, in eval.renderer's world).
2. Warm start (`attack.ensemble_warm_start`): a member after the first starts from the best patch
   judged so far (else from the attack's initial patch).
3. The patch returned is the best judged one over the members, in the selection's order (a judged
   success before a failure, then the lower judged objective); on a tie the earlier member's.
4. attack.stop.after_success: a member that stops so ends the ensemble; the later members are
   skipped (recorded as skipped).
5. Resume: every member's state is saved as attack_state.pt is (`save_state`), in a file of its
   own (`member_state_file`); a resumed run continues the member it was in, with the earlier
   members' finished states, so it returns the uninterrupted run's patch. When an earlier member
   has to run again (its budget grew), the later members start afresh from its new result.
6. With EOT (attack.eot.samples > 1; every member, imagination with attack.imagination=render)
   each member optimises over the conditions as its own mode does (Alg. 1 through `EotProblem`,
   the search over candidates x conditions, the unrolled model through `UnrolledEotProblem`: the
   K conditions rows of one batch), and the one judge every member's checks go to is the
   validation conditions' (`advrl.attack.robust.conditions_judge`, attack.eot.validation, every
   attack.eot.validate_every; the imagination member, chosen by its loss when it runs alone, is
   judged in the world as every member is): a member's judged patch is its best validated one
   (the higher share of succeeding conditions, then the lower mean objective), so members are
   compared, and the next one warm-started, on the same validation set. The held-out evaluation
   (eval.robust) is the returned patch's, as in every mode.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from advrl.attack.optimise import AttackState, IterationRecord, succeeded
from advrl.attack.state import load_state, save_state
from advrl.config.schema import ConfigError
from advrl.io.digest import sha256_json

log = logging.getLogger(__name__)

# on_iteration(iteration, record, patch) and save(state), as `optimise_patch` calls them
OnIteration = Callable[[int, IterationRecord, torch.Tensor], None]


# --- the members and their runs ----------------------------------------------------------------
@dataclass(frozen=True)
class Member:
    """One method of the ensemble: `run(state, on_iteration, save)` continues it from `state` to
    the end of its budget (or until attack.stop says) and returns (state, seconds); `steps` is
    its budget in iterations (the search's steps), where the next member's iterations start."""

    name: str
    run: Callable[[AttackState, OnIteration | None, Callable[[AttackState], None] | None],
                  tuple[AttackState, float]]
    steps: int


@dataclass
class MemberRun:
    """What a member did in this call: its state (None: skipped), this call's seconds and
    iterations, and the ensemble iteration its own iteration 0 is (the earlier members' steps)."""

    name: str
    state: AttackState | None
    seconds: float = 0.0
    iterations_run: int = 0
    offset: int = 0

    @property
    def skipped(self) -> bool:
        return self.state is None


@dataclass
class EnsembleState:
    """Every member's state in attack.ensemble's order (None: not started), and the member whose
    state last changed (what `save` writes)."""

    states: list[AttackState | None]
    running: int = 0


@dataclass
class EnsembleResult:
    patch: torch.Tensor          # the returned patch: the winning member's best judged one
    iteration: int               # its iteration, in the winning member's own count
    state: AttackState           # the winning member's state
    seconds: float               # of optimisation in this call, every member's
    iterations_run: int          # in this call, every member's
    members: list[MemberRun]
    won: int                     # the winning member's index
    history: list = field(default_factory=list, repr=False)


def start_state(patch: torch.Tensor) -> AttackState:
    """A member's first state, from `patch` (1, 1, h, w)."""
    p = patch.detach().clone()
    return AttackState(iteration=0, patch=p, best_patch=p.clone(), best_loss=float("inf"), best_iteration=-1)


def judged_key(state: AttackState) -> tuple[float, float]:
    """The selection's order of a member's best judged patch (lower is better): a judged success
    (or a higher share of succeeding conditions) first, then the lower judged objective."""
    return -float(state.chosen["success"]), float(state.chosen["loss"])


def best_member(runs: Sequence[MemberRun]) -> int | None:
    """The index of the run whose best judged patch is best (`judged_key`; on a tie the earlier
    one), or None when no run judged a patch."""
    best = None
    for i, r in enumerate(runs):
        if r.state is not None and r.state.chosen is not None:
            if best is None or judged_key(r.state) < judged_key(runs[best].state):
                best = i
    return best


def run_members(members: Sequence[Member], initial: torch.Tensor, warm_start: bool,
                state: EnsembleState | None = None, on_iteration: OnIteration | None = None,
                save: Callable[[EnsembleState], None] | None = None) -> list[MemberRun]:
    """The members in turn (from `state`'s states where given: a resumed run), the first from the
    patch `initial` (1, 1, h, w), a later one from the best judged patch so far with `warm_start`
    (else from `initial` too); a member stopped by after_success ends the ensemble. Returns every
    member's run. `on_iteration` sees the ensemble's iterations (a member's own plus the earlier
    members' steps); `save(state)` whenever a member saves its state."""
    states = [None] * len(members) if state is None else list(state.states)
    if len(states) != len(members):
        raise ValueError(f"the ensemble state holds {len(states)} members' states, the ensemble has {len(members)}")
    runs: list[MemberRun] = []
    offset, rerun = 0, False
    for i, member in enumerate(members):
        if runs and (runs[-1].skipped or runs[-1].state.stopped == "after_success"):
            runs.append(MemberRun(member.name, None, offset=offset))  # a member succeeded: the rest skipped
            states[i] = None
            offset += member.steps
            continue
        # a saved state continues only after unchanged earlier members (they start it, by the warm start)
        start = states[i] if not rerun else None
        if start is None:
            best = best_member(runs) if warm_start else None
            start = start_state(initial if best is None else runs[best].state.chosen["patch"])
        before = start.iteration

        def record(it, rec, patch, at=offset) -> None:
            on_iteration(at + it, rec, patch)

        def saved(st, at=i) -> None:
            states[at] = st
            save(EnsembleState(states, at))

        st, seconds = member.run(start, record if on_iteration is not None else None,
                                 saved if save is not None else None)
        states[i] = st
        rerun = rerun or st.iteration > before
        runs.append(MemberRun(member.name, st, seconds, st.iteration - before, offset))
        offset += member.steps
    return runs


def ensemble_result(runs: list[MemberRun], history: list) -> EnsembleResult:
    """The ensemble's result: the best judged patch over the members (`best_member`; no member
    judged any: the first member's best by its loss)."""
    won = best_member(runs)
    won = 0 if won is None else won
    patch, iteration = runs[won].state.returned_patch()
    return EnsembleResult(patch, iteration, runs[won].state, sum(r.seconds for r in runs),
                          sum(r.iterations_run for r in runs), runs, won, history)


# --- on a PhysicalPatchAttack --------------------------------------------------------------------
def member_attacks(attack) -> list:
    """The attack as each member runs it: its config with attack.mode the member's
    (`AttackConfig.member`), the same networks, simulators, condition pool and judge (with EOT
    the validation conditions'; a shallow copy of `attack`, whose plan is the member's: its
    budget, its checks)."""
    judge = attack.plan.selection.judge
    views = []
    for name in attack.cfg.attack.ensemble:
        cfg = dataclasses.replace(attack.cfg, attack=attack.cfg.attack.member(name))
        view = copy.copy(attack)
        view.cfg, view.setup = cfg, dataclasses.replace(attack.setup, cfg=cfg)
        view.plan = view.setup.plan(judge)
        views.append(view)
    return views


def generate_ensemble(attack, state: EnsembleState | None = None, on_iteration: OnIteration | None = None,
                      save: Callable[[EnsembleState], None] | None = None, progress: bool = True) -> EnsembleResult:
    """`attack` (attack.mode=ensemble) generated: its members in turn (`run_members`), the best
    judged patch returned; `state`: a resumed run's (`load_ensemble_state`)."""
    if state is not None and not isinstance(state, EnsembleState):
        raise ConfigError(f"generate(state=...) got a {type(state).__name__}: attack.mode=ensemble continues an "
                          f"EnsembleState (advrl.attack.ensemble.load_ensemble_state(run_dir, attack))")
    views, history = member_attacks(attack), []
    steps = [int(v.plan.schedule["iterations"]) for v in views]  # attack.iterations, or the search's steps

    def runner(view, offset: int):
        def run(st, on_it, sv):
            result = view.generate(st, on_it, sv, progress=progress)
            history.extend((offset + it, rec, patch) for it, rec, patch in result.history)
            return result.state, result.seconds
        return run

    members = [Member(name, runner(v, sum(steps[:i])), steps[i])
               for i, (name, v) in enumerate(zip(attack.cfg.attack.ensemble, views, strict=True))]
    runs = run_members(members, attack.fresh_state().patch, attack.cfg.attack.ensemble_warm_start, state,
                       on_iteration, save)
    return ensemble_result(runs, history)


# --- resume: a state file per member --------------------------------------------------------------
def member_state_file(run_dir: Path, index: int, name: str) -> Path:
    """Where member `index` (`name`) of an ensemble run saves its state."""
    return Path(run_dir) / f"attack_state.{index}.{name}.pt"


def member_digest(attack, index: int, name: str) -> str:
    """A member's state digest: the ensemble's (its config and inputs) and the member's place."""
    return sha256_json({"ensemble": attack.state_digest, "member": index, "name": name})


def ensemble_saver(run_dir: Path, attack) -> Callable[[EnsembleState], None]:
    """`save(state)` for `generate`: the running member's state into its file (atomically, as
    `save_state` writes attack_state.pt)."""
    views = member_attacks(attack)
    names = list(attack.cfg.attack.ensemble)

    def save(state: EnsembleState) -> None:
        i = state.running
        save_state(member_state_file(run_dir, i, names[i]), state.states[i], member_digest(attack, i, names[i]),
                   views[i].plan.schedule)

    return save


def load_ensemble_state(run_dir: Path, attack) -> EnsembleState | None:
    """The saved members' states of this config (`load_state` for each: a state of another config
    or schedule is refused, said in one line); a member after one without a state starts afresh
    (its start depended on it). None when no member's state is there."""
    views, names = member_attacks(attack), list(attack.cfg.attack.ensemble)
    states: list[AttackState | None] = []
    for i, (name, view) in enumerate(zip(names, views, strict=True)):
        path = member_state_file(run_dir, i, name)
        st = None
        if not states or states[-1] is not None:
            st = load_state(path, member_digest(attack, i, name), view.plan.schedule, attack.setup.device,
                            patch_shape=(1, 1, *attack.cfg.attack.patch_hw))
        elif path.is_file():
            log.warning("%s: member %s before it has no saved state: starting it afresh", path, names[i - 1])
        states.append(st)
    if all(s is None for s in states):
        return None
    at = max(i for i, s in enumerate(states) if s is not None)
    log.info("resuming the ensemble in member %d (%s)", at, names[at])
    return EnsembleState(states, at)


# --- metrics.json --------------------------------------------------------------------------------
def chosen_distance(state: AttackState) -> float | None:
    """The judged final distance of the member's best judged patch (the check that chose it)."""
    c = state.chosen
    for (it, loss, _), d in zip(state.checks, state.check_distances, strict=True):
        if int(it) == int(c["iteration"]) and float(loss) == float(c["loss"]) and np.isfinite(d):
            return float(d)
    return None


def ensemble_record(a, result: EnsembleResult) -> dict:
    """metrics.json's ``ensemble`` block: the members in their order, each with its best judged
    patch's distance and success, the budget it spent (iterations; the search's queries too), its
    optimisation seconds (over every session of a resumed run) and whether its patch was returned.
    ``validation``: with EOT the validation conditions every member was judged on (its
    ``judged_success`` the share that succeeded, ``judged_objective`` their mean objective,
    ``judged_distance`` the largest final distance); None: judged on the nominal window."""
    members = []
    for i, r in enumerate(result.members):
        entry = {"member": r.name, "skipped": r.skipped, "won": i == result.won}
        st = r.state
        if st is not None:
            judged = [d for d in st.check_distances if np.isfinite(d)]
            entry.update({
                "judged_distance": None if st.chosen is None else chosen_distance(st),
                "judged_success": None if st.chosen is None else st.chosen["success"],
                "judged_objective": None if st.chosen is None else float(st.chosen["loss"]),
                "best_judged_distance": min(judged) if judged else None,  # the closest any check came
                "successes": int(sum(succeeded(ok) for *_, ok in st.checks)),
                "iterations": int(st.iteration),
                "queries": int((st.optimiser or {}).get("queries", 0)) if r.name == "search" else None,
                "seconds": float(st.seconds), "stopped_by": st.stopped})
        members.append(entry)
    return {"members": members, "won": result.members[result.won].name, "warm_start": a.ensemble_warm_start,
            "validation": a.eot.validation if a.eot.on else None}


def ensemble_timing(result: EnsembleResult) -> dict:
    """metrics.json's timing entries for the whole ensemble: the first physical success (its
    ensemble iteration and the seconds of every member until then) and why it stopped early."""
    before, timing = 0.0, {"first_success_iteration": None, "first_success_s": None,
                           "stopped_by": None, "stopped_at": None}
    for r in result.members:
        st = r.state
        if st is None:
            continue
        if timing["first_success_s"] is None and st.first_success is not None:
            timing.update(first_success_iteration=r.offset + int(st.first_success["iteration"]),
                          first_success_s=before + float(st.first_success["seconds"]))
        if st.stopped == "after_success":
            timing.update(stopped_by=f"after_success ({r.name})", stopped_at=r.offset + int(st.iteration))
        before += float(st.seconds)
    return timing
