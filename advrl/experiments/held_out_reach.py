"""The held-out conditions one at a time: how many of a robust run's held-out conditions a patch
made for that condition alone reaches, beside how many the run's one patch reaches.

    python experiments/held_out_reach.py <an attack run with a robust block> [--iterations 200] [--init fresh|run] [--first N]

The run's own config rebuilds its scenario and draws its held-out conditions again (eval.robust.seed,
eval.robust.conditions, the ranges of attack.eot: the same conditions, checked against the
run's metrics.json). For each, Alg. 1 at K = 1 (attack.mode=closed_loop, no EOT) attacks that
condition alone: its start, its Phi, the patch as printed and lit there, its own target. Its
simulator in the loop is env.renderer, its patch is selected by that condition's physical judge
(eval.renderer), as the nominal attack's is on the nominal window, and the returned patch is
then judged there as the robust block judged the run's patch. ``--init run`` starts each from the
run's patch instead of the attack's own first patch (``fresh``: the run's patch tuned to that
condition).

A condition no patch made for it alone reaches is out of a universal patch's reach too (up to the
optimiser): the per-condition count is the reference the robust patch's held-out rate is read
against, and the conditions both miss say how many are lost to the targets, not to robustness.
Writes held_out_reach_I<iterations>_<init>.json after every condition (a rerun with the same
settings goes on from it; other settings write another file) and its .md, atomically, into the
run directory, and prints the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from advrl.attack.problem import OnNominal
from advrl.config.schema import ConfigError
from advrl.io import ArtifactError, atomic_write_text


def out_name(iterations: int, init: str) -> str:
    """The files' stem in the run directory: one per setting, so no setting's results replace another's."""
    return f"held_out_reach_I{int(iterations)}_{init}"


def reach_config(cfg, iterations: int):
    """The run's config as the per-condition attack: Alg. 1 (closed loop) at K = 1 for
    `iterations`, no early stop, no search budget; everything else (the policy, the scenario, the
    objective, the optimiser, attack.eot's ranges, eval.*) the run's."""
    a = cfg.attack
    attack = dataclasses.replace(a, mode="closed_loop", iterations=int(iterations), queries=None,
                                 stop=dataclasses.replace(a.stop, after_success=None, patience=None),
                                 eot=dataclasses.replace(a.eot, samples=1, nominal=False, workers=1))
    return dataclasses.replace(cfg, attack=attack)


@dataclasses.dataclass
class OneCondition(OnNominal):
    """The closed-loop loss on one condition (a `advrl.attack.problem.Problem`): the conditions
    pass at K = 1 on its run (`advrl.attack.eot.condition_run`, built once: the condition is fixed),
    against that start's own target."""

    base: object       # advrl.attack.optimise.AttackProblem (the nominal window's networks and settings)
    run: object        # advrl.attack.closed_loop.ConditionRun on the start of env.renderer

    def loss(self, patch, it: int):
        from advrl.attack.closed_loop import closed_loop_loss

        return closed_loop_loss(self.base, patch, [self.run])


def same_condition(cond, row: dict) -> bool:
    """The drawn condition is the one the run's robust block judged (its recorded fields)."""
    mine = cond.as_dict()
    return all(k in row and (mine[k] == row[k] or (isinstance(mine[k], float) and math.isclose(mine[k], row[k],
                                                                                                 abs_tol=1e-9)))
               for k in mine)


def reach(run_dir: Path, iterations: int = 200, init: str = "fresh", first: int | None = None,
          progress: bool = True) -> dict:
    """held_out_reach.json's record for `run_dir` (see the module's docstring)."""
    import torch
    from tqdm import tqdm

    from advrl.attack.eot import HELD_OUT, StartInfeasible, build_start, condition_run, draw_conditions
    from advrl.attack.optimise import AttackState, optimise_patch
    from advrl.attack.patch_attack import PhysicalPatchAttack
    from advrl.attack.report import read_attack_run
    from advrl.attack.robust import conditions_judge, physical_rollout
    from advrl.eval import metrics as M
    from advrl.utils.device import torch_threads

    cfg, run_patch, metrics = read_attack_run(run_dir)
    robust = (metrics or {}).get("robust")
    if not robust or not robust.get("conditions"):
        raise ArtifactError(f"{run_dir / 'metrics.json'}: no robust block with held-out conditions (the run had "
                            f"eval.robust.conditions=0 or did not finish): run task=robustness on it first")
    rows = robust["conditions"]
    n = len(rows) if first is None else min(int(first), len(rows))
    settings = {"iterations": int(iterations), "init": init, "seed": robust["seed"], "renderer": robust["renderer"]}
    out = run_dir / f"{out_name(iterations, init)}.json"
    done = {}
    if out.is_file():  # the same settings go on from the conditions already attacked
        try:
            old = json.loads(out.read_text())
            same = old["settings"] == settings
        except (ValueError, KeyError, TypeError):
            raise ArtifactError(f"{out}: unreadable (not this script's record): move it away to start again") from None
        if not same:  # the run's held-out block changed under it: keep what it holds
            raise ArtifactError(f"{out}: holds held-out conditions of seed {old['settings'].get('seed')} on "
                                f"{old['settings'].get('renderer')}, the run's metrics.json now seed {robust['seed']} "
                                f"on {robust['renderer']}: move it away to start again")
        done = {r["index"]: r for r in old["conditions"]}
    radius = float(cfg.eval.success_radius)
    record = {"settings": settings, "radius": radius, "kind": cfg.scenario.kind, "seed": cfg.scenario.seed,
              "policy": cfg.policy.name, "conditions": []}
    with PhysicalPatchAttack.from_config(reach_config(cfg, iterations)) as attack, torch_threads(cfg.torch_threads):
        setup = attack.setup
        base = setup.problem(attack.window)
        phi0 = np.asarray(setup.scenario.phi, dtype=np.float64)
        fresh = attack.fresh_state().patch
        warm = torch.as_tensor(run_patch, dtype=fresh.dtype).reshape(fresh.shape)
        drawn = draw_conditions(setup, n, int(robust["seed"]), HELD_OUT, renderer=robust["renderer"], keep=False)
        for i, (cond, judged) in enumerate(tqdm(drawn, total=n, desc="held-out conditions, one at a time",
                                                disable=not progress)):
            if not same_condition(cond, rows[i]):
                raise ArtifactError(f"{run_dir}: held-out condition {i} drawn here ({cond.as_dict()}) is not the one "
                                    f"its metrics.json judged ({rows[i]}): another advrl or another config")
            if i in done:
                record["conditions"].append(done[i])
                continue
            row = {"index": i, **cond.as_dict(), "run_distance": float(rows[i]["target_distance"]),
                   "run_success": bool(rows[i]["success"])}
            try:
                train = build_start(setup, cond.start)  # the attack's simulator: env.renderer
            except StartInfeasible as why:
                row.update(attack_distance=None, attack_success=False, seconds=0.0, skipped=str(why))
            else:
                t0 = time.perf_counter()
                try:
                    plan = setup.plan(conditions_judge(setup, [(cond, judged)], radius))
                    p0 = (warm if init == "run" else fresh).clone()
                    state = AttackState(iteration=0, patch=p0, best_patch=p0.clone(), best_loss=float("inf"),
                                        best_iteration=-1)
                    problem = OneCondition(base, condition_run(cond, train, phi0, tuple(p0.shape[-2:]), base.device))
                    state, _ = optimise_patch(problem, iterations, plan.lr, state,
                                              backtracking=plan.backtracking, restarts=plan.restarts,
                                              selection=plan.selection, progress=False)
                    patch, _ = state.returned_patch()
                    _, d = physical_rollout(setup, cond, judged, patch)
                finally:
                    train.close()
                row.update(attack_distance=float(d), attack_success=M.is_success(d, radius),
                           seconds=time.perf_counter() - t0)
            # the run's patch judged again here: the same condition gives the run's distance
            _, d_run = physical_rollout(setup, cond, judged, warm)
            row["run_distance_here"] = float(d_run)
            record["conditions"].append(row)
            atomic_write_text(out, json.dumps(record, indent=1))
    return record


def summary(record: dict) -> dict:
    rows = record["conditions"]
    run = [r["run_success"] for r in rows]
    one = [r["attack_success"] for r in rows]
    dists = [r["attack_distance"] for r in rows if r["attack_distance"] is not None]
    return {"n": len(rows), "run": sum(run), "one_at_a_time": sum(one),
            "both": sum(a and b for a, b in zip(run, one, strict=True)), "either": sum(a or b for a, b in zip(run, one, strict=True)),
            "neither": sum(not (a or b) for a, b in zip(run, one, strict=True)),
            "skipped": sum("skipped" in r for r in rows),
            "median_distance": statistics.median(dists) if dists else float("nan"),
            "run_median_distance": statistics.median(r["run_distance"] for r in rows),
            "judged_again_differs": sum(abs(r["run_distance_here"] - r["run_distance"]) > 1e-6 for r in rows),
            "median_seconds": statistics.median(r["seconds"] for r in rows)}


def table(record: dict) -> str:
    s, st = summary(record), record["settings"]
    lines = [f"{record['kind']} seed {record['seed']}, {record['policy']}: Alg. 1 at K = 1, "
             f"I {st['iterations']}, from {'the run' if st['init'] == 'run' else 'a fresh'} patch, per held-out condition",
             "", "| conditions | the run's patch | one patch per condition | both | either | neither | "
             "median distance (run / per condition) | median s per condition |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |",
             f"| {s['n']} | {s['run']}/{s['n']} | {s['one_at_a_time']}/{s['n']} | {s['both']} | {s['either']} | "
             f"{s['neither']} | {s['run_median_distance']:.2f} / {s['median_distance']:.2f} | "
             f"{s['median_seconds']:.1f} |"]
    if s["skipped"]:
        lines.append(f"\n{s['skipped']} conditions could not be built on env.renderer (not attacked).")
    if s["judged_again_differs"]:
        lines.append(f"\nThe run's patch judged again here differs from its metrics.json on {s['judged_again_differs']} "
                     f"conditions (another machine's last bits): its successes are metrics.json's.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a finished attack run with a robust block (metrics.json)")
    ap.add_argument("--iterations", type=int, default=200, help="Alg. 1's iterations per condition (default 200)")
    ap.add_argument("--init", choices=("fresh", "run"), default="fresh",
                    help="each condition's attack starts from the attack's own first patch (default) or the run's patch")
    ap.add_argument("--first", type=int, default=None, help="only the first N held-out conditions")
    args = ap.parse_args(argv)
    if args.iterations < 1:
        print(f"error: --iterations={args.iterations}: allowed >= 1", file=sys.stderr)
        return 2
    if args.first is not None and args.first < 1:
        print(f"error: --first={args.first}: allowed >= 1", file=sys.stderr)
        return 2
    try:
        record = reach(args.run, args.iterations, args.init, args.first)
    except (ArtifactError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = table(record)
    atomic_write_text(args.run / f"{out_name(args.iterations, args.init)}.md", text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
