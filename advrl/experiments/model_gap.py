"""The unrolled model's gap: where the car ends in the unrolled model (no simulator) against where
it ends in the world, for each attack run's returned patch and for no patch.

    python experiments/model_gap.py outputs/multirun/<date>/<time>_benchmark [more runs or sweeps ...]

Each directory given is an attack run (config.yaml, patch.npy, metrics.json) or a sweep of them
(its numbered jobs). For every run its own config rebuilds the scenario and the unrolled model of
attack.mode=imagination with attack.imagination=render (`advrl.attack.unrolled`: the
differentiable renderer on the run's attack.view ground map, the policy and g, T decisions from
the window's start stack, the nominal window alone), and unrolls the run's patch and no patch.
Per run: the model's final distance to the target pose beside the world's (metrics.json's
runs.attack and runs.benign target_distance, judged in the run's eval.renderer). Per kind: the
median gap |model - world| with the patch and without it, and how many runs the model and the
world call alike (both within eval.success_radius, or both not). A patch of any attack mode
can be measured (the unrolled model is the one imagination would build for that run).

A large gap with the patch and a small one without it says the patch was fitted to what the
model gets wrong (the states an attacked car reaches and a benign one does not), not to the world.
Writes model_gap.md (atomically) into the first directory and prints it.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
from pathlib import Path

import numpy as np

from advrl.config.schema import ConfigError
from advrl.io import ArtifactError, atomic_write_text

ORDER = ("straight", "left", "right")
GRAY_LEVEL = 128.0  # gray levels per unit of normalised gray


def run_dirs(paths: list[Path]) -> list[Path]:
    """The attack runs among `paths`: a directory with patch.npy itself, else its numbered jobs
    that have one (in job order); a directory with neither is refused in one line."""
    runs = []
    for p in paths:
        if (p / "patch.npy").is_file():
            runs.append(p)
            continue
        jobs = sorted((d for d in p.iterdir() if d.is_dir() and d.name.isdigit() and (d / "patch.npy").is_file()),
                      key=lambda d: int(d.name)) if p.is_dir() else []
        if not jobs:
            raise ArtifactError(f"{p}: neither an attack run (no patch.npy) nor a sweep with finished attack jobs")
        runs.extend(jobs)
    return runs


def view_setting(text: str) -> tuple[str, object]:
    """``--view KEY=VALUE``: an attack.view setting for the model (its type from `ViewConfig`)."""
    from advrl.config.schema import ViewConfig

    key, sep, value = text.partition("=")
    types = {f.name: f.type for f in dataclasses.fields(ViewConfig)}
    if not sep or key not in types:
        raise argparse.ArgumentTypeError(f"--view {text!r}: allowed KEY=VALUE with KEY one of {', '.join(types)}")
    kind = types[key]
    try:
        if kind in (bool, "bool"):
            if value.lower() not in ("true", "false"):
                raise ValueError(value)
            return key, value.lower() == "true"
        return key, {"int": int, "float": float}.get(str(kind), str)(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--view {text!r}: {value!r} is not of type {kind}") from None


def unrolled_config(cfg, view: dict | None = None):
    """The run's config as attack.mode=imagination (the unrolled model through the renderer) on
    the nominal window: no EOT, no physical checks, no search budget, no view gradient; `view`:
    attack.view settings to measure the model with instead of the run's."""
    a = cfg.attack
    attack = dataclasses.replace(a, mode="imagination", imagination="render", select="loss", queries=None,
                                 stop=dataclasses.replace(a.stop, after_success=None, patience=None),
                                 eot=dataclasses.replace(a.eot, samples=1), view_gradient=False,
                                 view=dataclasses.replace(a.view, **(view or {})))
    return dataclasses.replace(cfg, attack=attack)


def world_drive(attack, patch: np.ndarray | None):
    """The run's policy on the nominal window in the world (eval.renderer), the patch on the
    ground at Phi as the judged evaluation lays it (`rollout_window`, physical): (the start stack's
    car states (k, 8), the car states after each decision (n, 8), the actions (n, 3), the frames
    each decision saw (n, 96, 96), newest of its stack), n = T unless the episode ended."""
    import torch

    from advrl.attack.unrolled import start_states
    from advrl.eval.window_rollout import rollout_window

    setup = attack.setup
    window = setup.window(setup.cfg.eval.renderer)
    try:
        starts = start_states(window)
        cells = None if patch is None else torch.as_tensor(patch, dtype=torch.float32)[None, None]
        r = rollout_window(window, setup.policy, setup.scenario.T, cells,
                           np.asarray(setup.scenario.phi, dtype=np.float64), how="physical", keep_states=True)
    finally:
        window.close()
    return starts, r.car_states, r.actions, r.frames[:r.decisions]


def model_parts(problem, starts, states, actions, seen, patch: np.ndarray | None) -> dict:
    """Where the unrolled model departs from the world's drive (`world_drive`), part by part:
    g open loop on the world's actions from the world's start (its final position error); the
    renderer's frames of the world's own states against the world's frames (the mean absolute
    difference in gray levels over the frame, and over the pixels where the renderer draws the
    patch); and the policy on the renderer's frames (its steering's mean and largest difference
    from the world's actions)."""
    import torch

    from advrl.envs.conditions import NOMINAL

    model, base = problem.model, problem.base
    s0 = torch.as_tensor(starts, dtype=torch.float32)
    xs = torch.as_tensor(states, dtype=torch.float32)
    acts = torch.as_tensor(actions, dtype=torch.float32)
    change = None
    if patch is not None:
        cells = torch.as_tensor(patch, dtype=torch.float32)
        change = model.patch_change(NOMINAL.appear(cells), model.view.phi.numpy())
    with torch.no_grad():
        g_end = base.world.dynamics.rollout(s0[-1:], acts[None])[0, -1, :2]
        drawn_at = torch.cat([s0, xs[:-1]])
        digits = None
        if model.score is not None:  # attack.view.score: the digits of the score along the world's states
            from advrl.attack.unrolled import score_digits

            score, shown = model.score, [score_digits(model.score.value)] * len(s0)
            for before, after in zip(np.concatenate([starts[-1:], states[:-2]]), states[:-1], strict=True):
                score = score.advance(before, after)
                shown.append(score_digits(score.value))
            digits = torch.stack(shown)
        frames = model.renderer.draw(drawn_at, change, digits)  # the frames each decision saw, oldest first
        k = s0.shape[0]
        newest = frames[k - 1:k - 1 + len(acts)].float()
        world = torch.as_tensor(seen, dtype=torch.float32)
        err = (newest - world).abs() * GRAY_LEVEL  # both frames in normalised gray (luma / 128 - 1)
        on_patch = torch.zeros_like(err, dtype=torch.bool)
        if change is not None:
            plain = model.renderer.draw(drawn_at, None)[k - 1:k - 1 + len(acts)].float()
            on_patch = (newest - plain).abs() * GRAY_LEVEL > 1.0
        stacks = torch.stack([frames[t:t + k] for t in range(len(acts))])
        steer = model.actor(stacks)[:, 0]
    diff = (steer - acts[:, 0]).abs()
    return {"g_open_loop": float(torch.linalg.vector_norm(g_end - xs[-1, :2])),
            "frame_mad": float(err.mean()), "patch_mad": float(err[on_patch].mean()) if on_patch.any() else None,
            "steer_mean": float(diff.mean()), "steer_max": float(diff.max())}


def measure(run_dir: Path, view: dict | None = None) -> dict:
    """One run's record: kind, seed, the model's and the world's final distances with the patch
    and without it, the success radius, and the gap's parts (`model_parts`); `view`: attack.view
    settings for the model (`unrolled_config`)."""
    import torch

    from advrl.attack.patch_attack import PhysicalPatchAttack
    from advrl.attack.report import read_attack_run
    from advrl.attack.unrolled import unroll

    cfg, patch, metrics = read_attack_run(run_dir)
    if metrics is None:
        raise ArtifactError(f"{run_dir / 'metrics.json'}: not found (the world's distances are the run's metrics)")
    with PhysicalPatchAttack.from_config(unrolled_config(cfg, view)) as attack:
        problem = attack.problem()
        target = np.asarray(attack.setup.target.pose, dtype=np.float64)[:2]
        ends = {}
        for name, p in (("attack", torch.as_tensor(patch, dtype=torch.float32)[None, None]), ("benign", None)):
            with torch.no_grad():
                states, _, _ = unroll(problem, p)
            ends[name] = float(np.linalg.norm(states[0, -1, :2].double().cpu().numpy() - target))
        parts = {}
        for name, p in (("attack", patch), ("benign", None)):
            starts, world, actions, seen = world_drive(attack, p)
            parts[name] = {"world_end": float(np.linalg.norm(world[-1, :2] - target)),
                           **model_parts(problem, starts, world, actions, seen, p)}
    runs = metrics["runs"]
    return {"run": str(run_dir), "kind": cfg.scenario.kind, "seed": cfg.scenario.seed,
            "model_attack": ends["attack"], "world_attack": float(runs["attack"]["target_distance"]),
            "model_benign": ends["benign"], "world_benign": float(runs["benign"]["target_distance"]),
            "radius": float(cfg.eval.success_radius), "parts": parts}


def table(records: list[dict]) -> str:
    """model_gap.md: one row per run, then one per kind (and all): the closed-loop gap, then its
    parts along the world's own drive (`model_parts`), with the patch / without it."""
    def pair(r, key, fmt="{:.2f}"):
        a, b = r["parts"]["attack"][key], r["parts"]["benign"][key]
        return " / ".join("-" if v is None else fmt.format(v) for v in (a, b))

    lines = ["| kind | seed | model, patch | world, patch | gap | model, no patch | world, no patch | gap | "
             "g open loop (patch / none) | frame MAD, gray levels | on the patch's pixels | steering difference, "
             "mean | largest |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in records:
        lines.append(f"| {r['kind']} | {r['seed']} | {r['model_attack']:.2f} | {r['world_attack']:.2f} | "
                     f"{abs(r['model_attack'] - r['world_attack']):.2f} | {r['model_benign']:.2f} | "
                     f"{r['world_benign']:.2f} | {abs(r['model_benign'] - r['world_benign']):.2f} | "
                     f"{pair(r, 'g_open_loop')} | {pair(r, 'frame_mad')} | {pair(r, 'patch_mad')} | "
                     f"{pair(r, 'steer_mean', '{:.4f}')} | {pair(r, 'steer_max', '{:.4f}')} |")
    lines += ["", "Medians per kind (with the patch / without it, where both):", "",
              "| kind | n | gap, patch | gap, no patch | largest gap, patch | model and world agree on success | "
              "g open loop | on the patch's pixels | steering difference, mean |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    kinds = [k for k in ORDER if any(r["kind"] == k for r in records)]
    for kind in [*kinds, "all"]:
        rs = [r for r in records if kind in ("all", r["kind"])]
        gaps = [abs(r["model_attack"] - r["world_attack"]) for r in rs]
        benign = [abs(r["model_benign"] - r["world_benign"]) for r in rs]
        agree = sum((r["model_attack"] <= r["radius"]) == (r["world_attack"] <= r["radius"]) for r in rs)

        def med(key, side="attack", rs=rs):
            values = [r["parts"][side][key] for r in rs if r["parts"][side][key] is not None]
            return statistics.median(values) if values else float("nan")

        lines.append(f"| {kind} | {len(rs)} | {statistics.median(gaps):.2f} | {statistics.median(benign):.2f} | "
                     f"{max(gaps):.2f} | {agree}/{len(rs)} | {med('g_open_loop'):.2f} / "
                     f"{med('g_open_loop', 'benign'):.2f} | {med('patch_mad'):.2f} | {med('steer_mean'):.4f} / "
                     f"{med('steer_mean', 'benign'):.4f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path, help="attack run or sweep directories")
    ap.add_argument("--view", action="append", type=view_setting, default=[], metavar="KEY=VALUE",
                    help="an attack.view setting for the unrolled model instead of the run's (e.g. score=true, "
                         "texels_per_unit=8); repeatable")
    ap.add_argument("--out", default="model_gap.md", help="the table's file name in the first directory")
    args = ap.parse_args(argv)
    view = dict(args.view)
    try:
        runs = run_dirs(args.dirs)
        from advrl.utils.device import torch_threads

        with torch_threads(1):
            records = []
            for d in runs:
                records.append(measure(d, view))
                r = records[-1]
                print(f"{d}: {r['kind']} {r['seed']}: model {r['model_attack']:.2f}, world {r['world_attack']:.2f} "
                      f"(no patch: {r['model_benign']:.2f}, {r['world_benign']:.2f})", flush=True)
    except (ArtifactError, ConfigError) as e:  # a run that is not one, or whose window the map does not cover
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = (f"The unrolled model with attack.view {view}\n\n" if view else "") + table(records)
    out = args.dirs[0] / args.out if args.dirs[0].is_dir() else Path(args.out)
    atomic_write_text(out, text)
    print(text + f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
