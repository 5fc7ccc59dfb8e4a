"""The attack's resumable state in the run directory (attack_state.pt).

Saved every `attack.save_every` iterations; a run started again in the same directory continues
from it when that gives the numbers a fresh run would (the same optimisation config and input
files, and the same schedule of restarts and selection checks), and starts afresh otherwise,
saying why in one line.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import torch

from advrl.attack.optimise import AttackState, Restarts, Selection
from advrl.io import ArtifactError, atomic_write_with, error_summary

log = logging.getLogger(__name__)
STATE_FILE = "attack_state.pt"

# Keys the optimisation does not depend on: changing one keeps a saved attack state (whether more
# attack.iterations may continue it is `load_state`'s to decide). The rest of eval.* judges the
# patches the selection checks (attack.select).
NOT_THE_OPTIMISATION = ("attack.iterations", "eval.seeds", "eval.random_patches", "eval.margin", "rollout",
                        "robustness", "trainer", "policy.train", "resume")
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
               "checks": torch.tensor(state.checks, dtype=torch.float64).reshape(-1, 3),
               "check_distances": torch.tensor(state.check_distances, dtype=torch.float64),
               "seconds": float(state.seconds), "first_success": state.first_success}
    atomic_write_with(path, lambda f: torch.save(payload, f))


def load_state(path: Path, digest: str, schedule: dict, device,
               patch_shape: tuple[int, ...] | None = None) -> AttackState | None:
    """The saved attack state when continuing it gives what a fresh run would; None (start
    afresh, said in one line) otherwise.

    It must have been made with this `digest` (the optimisation's config and input files) and
    fit this run's `schedule` (`run_schedule`, `why_not_continue`): at most at its iterations,
    the same restart schedule (with several starts their switches depend on attack.iterations;
    with one start nothing does), and no selection check off this run's period. A state that
    would be continued but cannot be (a patch not of `patch_shape`, this run's (1, 1, h, w), or
    not finite; checks not (n, 3)): `ArtifactError` naming the file.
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
    broken = _unusable(d, patch_shape)
    if broken is not None:
        raise ArtifactError(f"{path}: not a usable attack state: {broken}; delete it to start afresh")
    log.info("resuming the attack at iteration %d (best loss %.5f)", d["iteration"], d["best_loss"])
    return AttackState(iteration=d["iteration"], patch=d["patch"].to(device),
                       best_patch=d["best_patch"].to(device), best_loss=d["best_loss"],
                       best_iteration=d["best_iteration"], losses=d["losses"].tolist(),
                       optimiser=d.get("optimiser"), lr=d.get("lr"), since_best=int(d.get("since_best", 0)),
                       backtracks=d["backtracks"].tolist(),
                       candidate=_device_record(d["candidate"], device), chosen=_device_record(d["chosen"], device),
                       checks=[[int(i), float(v), ok if 0.0 < ok < 1.0 else bool(ok)] for i, v, ok in d["checks"].tolist()],
                       check_distances=_check_distances(d), seconds=float(d.get("seconds", 0.0)),
                       first_success=d.get("first_success"))


# The entries of the selection's records (`AttackState.candidate`, `.chosen`) a resumed run reads.
RECORD_ENTRIES = {"candidate": ("patch", "loss", "iteration"), "chosen": ("patch", "loss", "success", "iteration")}


def _unusable(d: dict, patch_shape: tuple[int, ...] | None) -> str | None:
    """What in a saved state (its entries of the right types) a resumed run could not continue
    from, or None: a patch (the current, best, candidate, chosen one, Adam's moments of it) not
    of `patch_shape` (when given) or not finite, a NaN best loss, checks that are not (n, 3)."""
    shape = None if patch_shape is None else tuple(int(n) for n in patch_shape)
    patches = {"patch": d["patch"], "best_patch": d["best_patch"]}
    for name, keys in RECORD_ENTRIES.items():
        rec = d[name]
        if rec is not None:
            missing = [k for k in keys if k not in rec]
            if missing:
                return f"its {name} record lacks {', '.join(missing)}"
            patches[f"{name} patch"] = rec["patch"]
    optimiser = d.get("optimiser")
    if optimiser is not None and not isinstance(optimiser, dict):
        return f"its optimiser state is a {type(optimiser).__name__}, not a dict"
    for param in ((optimiser or {}).get("state") or {}).values():
        for key, value in (param.items() if isinstance(param, dict) else ()):
            if isinstance(value, torch.Tensor) and value.dim() > 0:
                patches[f"optimiser's {key}"] = value
    for name, t in patches.items():
        if not isinstance(t, torch.Tensor):
            return f"its {name} is a {type(t).__name__}, not a tensor"
        if shape is not None and tuple(t.shape) != shape:
            return f"its {name} is {tuple(t.shape)}, not this run's {shape} (attack.patch_hw)"
        if not torch.isfinite(t).all():
            return f"its {name} holds non-finite values (nan or inf)"
    if math.isnan(d["best_loss"]):
        return "its best loss is nan"
    if d["checks"].dim() != 2 or d["checks"].shape[1] != 3:
        return f"its checks are {tuple(d['checks'].shape)}, not (n, 3) (iteration, loss, success)"
    return None


def _check_distances(d: dict) -> list[float]:
    """The saved checks' distances (a state saved before they were recorded: nan, none known)."""
    saved = d.get("check_distances")
    if isinstance(saved, torch.Tensor) and saved.numel() == d["checks"].shape[0]:
        return [float(v) for v in saved.tolist()]
    return [float("nan")] * d["checks"].shape[0]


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
