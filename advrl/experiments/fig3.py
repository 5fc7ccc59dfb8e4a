"""Fig. 3 of the paper (trajectories: benign, random patches, attacked, target), from run outputs only.

    # the three scenarios, then one figure with a panel per scenario
    python -m advrl.run -m +experiment=straight,left,right
    python experiments/fig3.py outputs/multirun/<date>/<time>_attack

    # one attack run
    python experiments/fig3.py outputs/runs/<date>/<time>_attack

Reads each job's trajectories.npz (the paths task=attack drew in its trajectories.png) and
metrics.json (verified against its finished.json, as `advrl.eval.sweep` does). Panels: one column per scenario (straight, left, right), the first
--per-scenario jobs of each by seed (0: all of them) as rows. Writes fig3.png into the directory
given (or --out) and prints where. Jobs without metrics.json or trajectories.npz are refused
(the message lists them) unless --allow-missing.
"""

from __future__ import annotations

import io
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from advrl.eval.plots import draw_trajectories
from advrl.eval.sweep import ATTACK_SCHEMA, finished_results, read_job_result
from advrl.experiments import figure_parser, loaded, warn_left_out
from advrl.io import ArtifactError, atomic_write_bytes, error_summary

FILE = "trajectories.npz"
KEYS = ("track_xy", "phi", "benign", "attack", "random", "target", "target_pose", "success_radius")
ORDER = ("straight", "left", "right")


def load_run(run_dir: Path) -> dict:
    """A run's trajectories (KEYS) and its metrics.json as "metrics"."""
    f = run_dir / FILE
    if not f.is_file():
        raise ArtifactError(f"{f}: not found (runs made before task=attack saved {FILE} have only "
                            f"trajectories.png: re-run them)")
    try:
        with np.load(f, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as e:  # truncated (a bad zip, CRC or stream), not an npz, pickled objects
        raise ArtifactError(f"{f}: not a readable npz ({error_summary(e)})") from None
    missing = [k for k in KEYS if k not in d]
    if missing:
        raise ArtifactError(f"{f}: lacks {missing}")
    d["metrics"] = read_job_result(run_dir, "metrics.json", ATTACK_SCHEMA)
    d["run_dir"] = run_dir
    return d


def load(path: Path, allow_missing: bool = False) -> tuple[list[dict], list[str]]:
    """(runs, problems) from an attack run directory or a sweep of them."""
    if (path / "metrics.json").is_file():
        return [load_run(path)], []
    if not path.is_dir():
        raise ArtifactError(f"{path}: no such directory")
    jobs, problems = finished_results(path, allow_missing)
    runs = []
    for j in jobs:
        try:
            runs.append(load_run(j.path))
        except ArtifactError as e:
            problems.append(f"{j.path.name}: {e}")
    if problems and not allow_missing:
        raise ArtifactError(f"{path}: {len(problems)} job(s) missing or broken: " + "; ".join(problems)
                            + " (pass --allow-missing to plot the others)")
    if not runs:
        raise ArtifactError(f"{path}: no job with {FILE}")
    return runs, problems


def select(runs: list[dict], per_scenario: int) -> list[list[dict]]:
    """Columns (one per scenario, paper order first) of the first `per_scenario` runs by seed."""
    by = defaultdict(list)
    for r in runs:
        by[r["metrics"]["scenario"]].append(r)
    kinds = [k for k in ORDER if k in by] + sorted(k for k in by if k not in ORDER)
    cols = []
    for k in kinds:
        col = sorted(by[k], key=lambda r: (r["metrics"]["seed"], str(r["run_dir"])))
        cols.append(col if per_scenario <= 0 else col[:per_scenario])
    return cols


def draw(ax, r: dict, legend: bool) -> None:
    """One run's panel: road centre line, Phi, the target radius and every path (as trajectories.png),
    with square limits so that every panel keeps equal axes."""
    paths = {"random": list(r["random"]), "benign": [r["benign"]], "target": [r["target"]], "attack": [r["attack"]]}
    draw_trajectories(ax, r["track_xy"], r["phi"], paths, r["target_pose"], float(r["success_radius"]), square=True)
    ax.tick_params(labelsize=7)
    m = r["metrics"]
    att = m["runs"]["attack"]
    ax.set_title(f"{m['scenario']} seed {m['seed']} (eps {m['eps']:g}, T {m['T']})\n"
                 f"attack: {'success' if att['success'] else 'miss'}, {att['target_distance']:.1f} from the target",
                 fontsize=8)
    if legend:
        ax.legend(fontsize=6, loc="best")


def figure_png(cols: list[list[dict]]) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nrows = max(len(c) for c in cols)
    fig, axes = plt.subplots(nrows, len(cols), figsize=(4.2 * len(cols), 4.2 * nrows), dpi=120, squeeze=False)
    for ci, col in enumerate(cols):
        for ri in range(nrows):
            ax = axes[ri, ci]
            if ri < len(col):
                draw(ax, col[ri], legend=(ci == 0 and ri == 0))
            else:
                ax.axis("off")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def main(argv=None) -> int:
    ap = figure_parser(__doc__, "an attack run directory", "fig3.png")
    ap.add_argument("--per-scenario", type=int, default=1, help="runs per scenario, by seed (0: all)")
    a = ap.parse_args(argv)
    got = loaded(load, a.path, a.allow_missing)
    if got is None:
        return 2
    runs, problems = got
    warn_left_out(problems)
    cols = select(runs, a.per_scenario)
    out = a.out or a.path / "fig3.png"
    atomic_write_bytes(out, figure_png(cols))
    print(f"wrote {out} ({sum(len(c) for c in cols)} panel(s): {', '.join(c[0]['metrics']['scenario'] for c in cols)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
