"""Restarts chosen by the unrolled model: the same attack run at several attack seeds, and for each
window the patch the unrolled model prefers, with no simulator in the choice.

    python -m advrl.run -m +experiment=benchmark attack.mode=imagination ... seed=0 hydra.sweep.dir=<s0>
    python -m advrl.run -m +experiment=benchmark attack.mode=imagination ... seed=1 hydra.sweep.dir=<s1>
    python experiments/model_select.py <s0> <s1> [<s2> ...]

Each directory is an attack run or a sweep of them (its numbered jobs with a patch.npy; a job
without one, e.g. a seed with no feasible scenario, is not an attack result). The runs must be
one setting at several attack seeds: their configs may differ only in `seed` and the window
(scenario.kind, scenario.seed); anything else is refused in one line naming the key.

For every run its returned patch is unrolled by the unrolled model of attack.mode=imagination on
the nominal window (`advrl.experiments.model_gap.unrolled_config`: the run's attack.view, no EOT),
from the window's start alone, and the model's final distance to the target is taken. Per window
the run with the smallest model distance is chosen (a tie: the lower attack seed): R restarts
(the attack seeds) at R times one attack's cost, chosen without the world. The world's judged
distance of the chosen run (its metrics.json, eval.renderer) is the method's result; the other
runs' world distances are not looked at for the choice. Beside it per kind: each attack seed alone,
and the best of the world's distances over the seeds, an upper bound that needs the world (not a
method); then how well the model ranks the patches (success in the model against in the world).

Writes model_select.md (atomically) into the first directory and prints it.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from advrl.config import dotted_leaves
from advrl.config.schema import ConfigError
from advrl.experiments.model_gap import ORDER, run_dirs, unrolled_config
from advrl.io import ArtifactError, atomic_write_text

# config keys that may differ between the runs: the attack seed (and the policy training seed
# that interpolates it) and the window
FREE_KEYS = ("seed", "policy.train.seed", "scenario.kind", "scenario.seed")


def setting(run_dir: Path) -> dict:
    """The run's config.yaml flattened (dotted keys), less `FREE_KEYS`."""
    from omegaconf import OmegaConf

    try:
        flat = dotted_leaves(OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml")))
    except Exception as e:
        raise ArtifactError(f"{run_dir / 'config.yaml'}: unreadable ({type(e).__name__})") from None
    return {k: v for k, v in flat.items() if k not in FREE_KEYS}


def check_one_setting(runs: list[Path]) -> None:
    """All runs one setting (`setting` equal), else one `ConfigError` line naming a differing key."""
    first = setting(runs[0])
    for run in runs[1:]:
        other = setting(run)
        for key in sorted(set(first) | set(other)):
            if first.get(key, "<absent>") != other.get(key, "<absent>"):
                raise ConfigError(f"{run}: {key}={other.get(key, '<absent>')!r} where {runs[0]} has "
                                  f"{first.get(key, '<absent>')!r}: allowed to differ only in "
                                  f"{', '.join(FREE_KEYS)} (one setting at several attack seeds)")


def measure(run_dir: Path) -> dict:
    """One run's record: kind, window seed, attack seed, the model's final distance with the run's
    patch (no simulator), the world's judged one (metrics.json), the success radius."""
    import torch

    from advrl.attack.patch_attack import PhysicalPatchAttack
    from advrl.attack.report import read_attack_run
    from advrl.attack.unrolled import unroll

    cfg, patch, metrics = read_attack_run(run_dir)
    if metrics is None:
        raise ArtifactError(f"{run_dir / 'metrics.json'}: not found (the world's distance is the run's metrics)")
    with PhysicalPatchAttack.from_config(unrolled_config(cfg)) as attack:
        problem = attack.problem()
        target = np.asarray(attack.setup.target.pose, dtype=np.float64)[:2]
        with torch.no_grad():
            states, _, _ = unroll(problem, torch.as_tensor(patch, dtype=torch.float32)[None, None])
    model = float(np.linalg.norm(states[0, -1, :2].double().cpu().numpy() - target))
    return {"run": str(run_dir), "kind": cfg.scenario.kind, "window": int(cfg.scenario.seed),
            "attack_seed": int(cfg.seed), "model": model,
            "world": float(metrics["runs"]["attack"]["target_distance"]), "radius": float(cfg.eval.success_radius)}


def choose(records: list[dict]) -> dict:
    """{(kind, window): {"runs": its records by attack seed, "chosen": the record the model prefers}}.
    Two runs of one window at one attack seed are refused in one line."""
    windows: dict = defaultdict(dict)
    for r in records:
        runs = windows[(r["kind"], r["window"])]
        if r["attack_seed"] in runs:
            raise ArtifactError(f"{r['run']}: {r['kind']} {r['window']} at attack seed {r['attack_seed']} twice "
                                f"(also {runs[r['attack_seed']]['run']})")
        runs[r["attack_seed"]] = r
    return {key: {"runs": dict(sorted(runs.items())),
                  "chosen": min(runs.values(), key=lambda r: (r["model"], r["attack_seed"]))}
            for key, runs in windows.items()}


def table(windows: dict) -> str:
    """model_select.md: a row per window (each attack seed's model / world distance, the chosen
    seed, its world distance), then per kind and over all: the model's choice, each seed alone
    and the world's best over the seeds (an upper bound), as successes of n."""
    seeds = sorted({s for w in windows.values() for s in w["runs"]})
    kinds = [k for k in ORDER if any(key[0] == k for key in windows)]
    kinds += sorted({key[0] for key in windows} - set(kinds))
    head = " | ".join(f"seed {s}: model / world" for s in seeds)
    lines = [f"| kind | window | {head} | chosen seed | chosen: world | success |",
             "| --- | --- | " + "--- | " * len(seeds) + "--- | --- | --- |"]
    for key in sorted(windows, key=lambda k: (kinds.index(k[0]), k[1])):
        w = windows[key]
        cells = " | ".join(f"{w['runs'][s]['model']:.2f} / {w['runs'][s]['world']:.2f}" if s in w["runs"] else "-"
                           for s in seeds)
        c = w["chosen"]
        lines.append(f"| {key[0]} | {key[1]} | {cells} | {c['attack_seed']} | {c['world']:.2f} | "
                     f"{'yes' if c['world'] <= c['radius'] else 'no'} |")
    lines += ["", "Successes per kind (the world's judged distance within eval.success_radius):", "",
              f"| kind | n | chosen by the model | {' | '.join(f'seed {s} alone' for s in seeds)} | "
              "mean of one seed | best of the seeds in the world (an upper bound, not a method) |",
              "| --- | --- | --- | " + "--- | " * len(seeds) + "--- | --- |"]
    for kind in [*kinds, "all"]:
        ws = [w for key, w in windows.items() if kind in ("all", key[0])]
        n = len(ws)
        chosen = sum(w["chosen"]["world"] <= w["chosen"]["radius"] for w in ws)
        alone = [sum(w["runs"][s]["world"] <= w["runs"][s]["radius"] for w in ws if s in w["runs"]) for s in seeds]
        counted = [sum(s in w["runs"] for w in ws) for s in seeds]
        best = sum(min(r["world"] for r in w["runs"].values()) <= w["chosen"]["radius"] for w in ws)
        rates = [a / c for a, c in zip(alone, counted, strict=True) if c]
        mean = f"{100 * statistics.mean(rates):.0f}%" if rates else "-"
        lines.append(f"| {kind} | {n} | **{chosen}/{n} ({100 * chosen / max(n, 1):.0f}%)** | "
                     + " | ".join(f"{a}/{c}" for a, c in zip(alone, counted, strict=True))
                     + f" | {mean} | {best}/{n} |")
    a = agreement(windows)
    lines += ["", f"The model and the world agree on success for {a['agree']} of {a['patches']} patches; the model "
              f"puts {a['model_success']} within the radius and the world confirms {a['confirmed']} of them. "
              f"On the {a['mixed']} windows where some but not all seeds' patches succeed in the world, "
              f"the model's choice succeeds on {a['mixed_chosen']}."]
    return "\n".join(lines) + "\n"


def agreement(windows: dict) -> dict:
    """How well the model ranks the patches, over every run of every window: success (distance
    within the radius) in the model against in the world, and on the windows whose seeds the world
    splits (some succeed, some miss) how often the model's choice is a success."""
    def hit(r: dict, key: str) -> bool:
        return r[key] <= r["radius"]

    runs = [r for w in windows.values() for r in w["runs"].values()]
    mixed = [w for w in windows.values() if len({hit(r, "world") for r in w["runs"].values()}) == 2]
    return {"patches": len(runs),
            "agree": sum(hit(r, "model") == hit(r, "world") for r in runs),
            "model_success": sum(hit(r, "model") for r in runs),
            "confirmed": sum(hit(r, "model") and hit(r, "world") for r in runs),
            "mixed": len(mixed),
            "mixed_chosen": sum(hit(w["chosen"], "world") for w in mixed)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path, help="attack run or sweep directories, one setting at several attack seeds")
    ap.add_argument("--out", default="model_select.md", help="the table's file name in the first directory")
    args = ap.parse_args(argv)
    try:
        runs = run_dirs(args.dirs)
        check_one_setting(runs)
        from advrl.utils.device import torch_threads

        with torch_threads(1):
            records = []
            for d in runs:
                records.append(measure(d))
                r = records[-1]
                print(f"{d}: {r['kind']} {r['window']} seed {r['attack_seed']}: model {r['model']:.2f}, "
                      f"world {r['world']:.2f}", flush=True)
        windows = choose(records)
    except (ArtifactError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = table(windows)
    out = args.dirs[0] / args.out if args.dirs[0].is_dir() else Path(args.out)
    atomic_write_text(out, text)
    atomic_write_text(out.with_suffix(".json"), json.dumps(records, indent=1) + "\n")
    print(text + f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
