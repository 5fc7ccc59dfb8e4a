"""Fig. 3 of the paper (trajectories: benign, random patches, attacked, target), from run outputs only.

    # the three scenarios, then one figure with a panel per scenario
    python -m advrl.run -m +experiment=straight,left,right
    python experiments/fig3.py outputs/multirun/<date>/<time>_attack

    # one attack run
    python experiments/fig3.py outputs/runs/<date>/<time>_attack

Reads each job's trajectories.npz (the paths task=attack drew in its trajectories.png) and
metrics.json (verified against its finished.json, as `advrl.eval.sweep` does). Panels, in world
units and to scale: one column per scenario (straight, left, right), every job of it as a row,
by seed; --per-scenario N plots the first N of each and names the jobs it leaves out. A column
of more than 12 jobs is refused (pass --per-scenario). Writes fig3.png (300 dpi) and fig3.pdf
into the directory given (or --out) and prints where. Jobs without metrics.json or
trajectories.npz, or whose arrays hold NaN or have the wrong shape, are refused (the message
names each with the file and the array) unless --allow-missing.
"""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from advrl.eval.plots import agg_pyplot, centre_line_tiles, draw_trajectories, legend_handlers, save_figure
from advrl.eval.sweep import ATTACK_SCHEMA, finished_results, read_job_result
from advrl.experiments import figure_out, figure_parser, loaded, warn_left_out
from advrl.io import ArtifactError, error_summary

FILE = "trajectories.npz"
KEYS = ("track_xy", "phi", "benign", "attack", "random", "target", "target_pose", "success_radius")
# each array's dimensions: "n" any length >= 1, "n0" any length, ">=k" at least k, an int exactly
SHAPES = {"track_xy": ("n", 2), "phi": (4, 2), "benign": ("n", ">=2"), "attack": ("n", ">=2"),
          "random": ("n0", "n", ">=2"), "target": ("n", ">=2"), "target_pose": (">=2",), "success_radius": (),
          "road_tiles": ("n", 4, 2), "kerbs": ("n0", 4, 2), "patch": ("n", "n")}
ORDER = ("straight", "left", "right")
MAX_ROWS = 12  # jobs of one scenario that one figure holds (a row of panels each)


def _dims_ok(shape: tuple, dims: tuple) -> bool:
    def ok(n: int, d) -> bool:
        if d == "n0":
            return True
        if d == "n":
            return n >= 1
        if isinstance(d, str):
            return n >= int(d[2:])
        return n == d

    return len(shape) == len(dims) and all(ok(n, d) for n, d in zip(shape, dims, strict=True))


def _check_array(f: Path, key: str, a: np.ndarray) -> None:
    """`ArtifactError` naming `f` and `key` unless `a` is a finite number array of `SHAPES[key]`."""
    dims = SHAPES[key]
    if a.dtype.kind not in "fiub":
        raise ArtifactError(f"{f}: {key} holds {a.dtype} values, expected numbers")
    if not _dims_ok(a.shape, dims):
        want = "(" + ", ".join(str(d) for d in dims) + ("," if len(dims) == 1 else "") + ")"
        raise ArtifactError(f"{f}: {key} has shape {a.shape}, expected {want}")
    bad = int(np.size(a) - np.isfinite(a).sum())
    if bad:
        raise ArtifactError(f"{f}: {key} holds {bad} NaN or infinite value(s) of {np.size(a)}: a figure needs "
                            f"finite numbers (re-run the job)")
    if key == "success_radius" and not a > 0:
        raise ArtifactError(f"{f}: success_radius is {float(a):g}, expected > 0")


def load_run(run_dir: Path) -> dict:
    """A run's trajectories (KEYS, each checked finite and of its shape; road_tiles, kerbs and
    patch where written: else the road is rebuilt from its centre line and the patch read from
    patch.npy) and its metrics.json as "metrics"."""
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
    source = {k: f for k in d}
    if "patch" not in d:  # written before trajectories.npz held the patch: the run's own patch.npy
        source["patch"] = run_dir / "patch.npy"
        try:
            d["patch"] = np.load(source["patch"], allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise ArtifactError(f"{f}: lacks the patch, and {source['patch']} is not a readable array "
                                f"({error_summary(e)})") from None
    for k in SHAPES:
        if k in d:
            _check_array(source[k], k, d[k])
    if "road_tiles" not in d:  # written before trajectories.npz held the road's tiles
        from gymnasium.envs.box2d.car_racing import TRACK_WIDTH

        d["road_tiles"] = centre_line_tiles(d["track_xy"], TRACK_WIDTH)
    d.setdefault("kerbs", np.zeros((0, 4, 2)))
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


def job_name(r: dict) -> str:
    m = r["metrics"]
    return f"{r['run_dir'].name} ({m['scenario']} seed {m['seed']})"


def select(runs: list[dict], per_scenario: int = 0) -> tuple[list[list[dict]], list[dict]]:
    """(columns, left out): one column per scenario (paper order first) of its runs by seed, the
    first `per_scenario` of each (0: all), and the runs that leaves out."""
    by = defaultdict(list)
    for r in runs:
        by[r["metrics"]["scenario"]].append(r)
    kinds = [k for k in ORDER if k in by] + sorted(k for k in by if k not in ORDER)
    cols, left_out = [], []
    for k in kinds:
        col = sorted(by[k], key=lambda r: (r["metrics"]["seed"], str(r["run_dir"])))
        keep = len(col) if per_scenario <= 0 else per_scenario
        cols.append(col[:keep])
        left_out.extend(col[keep:])
    return cols, left_out


def too_many_rows(cols: list[list[dict]]) -> str | None:
    """Why `cols` do not fit one figure (a column of more than `MAX_ROWS` jobs), or None."""
    big = [(c[0]["metrics"]["scenario"], len(c)) for c in cols if len(c) > MAX_ROWS]
    if not big:
        return None
    return (", ".join(f"{n} {k} jobs" for k, n in big) + f": one figure holds {MAX_ROWS} rows; pass "
            f"--per-scenario N (N <= {MAX_ROWS}) to plot the first N of each scenario by seed (the others are named)")


def draw(ax, r: dict) -> None:
    """One run's panel: the road, the patch at Phi, the target radius and every path (as
    trajectories.png), with square limits so that every panel keeps equal axes."""
    paths = {"random": list(r["random"]), "benign": [r["benign"]], "target": [r["target"]], "attack": [r["attack"]]}
    draw_trajectories(ax, r["road_tiles"], r["kerbs"], r["phi"], r["patch"], paths, r["target_pose"],
                      float(r["success_radius"]), square=True)
    ax.tick_params(labelsize=7)
    ax.xaxis.label.set_size(8)
    ax.yaxis.label.set_size(8)
    m = r["metrics"]
    att = m["runs"]["attack"]
    verdict = "success" if att["success"] else "miss"
    ax.set_title(f"{m['scenario']} seed {m['seed']} (eps {m['eps']:g}, T {m['T']}; job {r['run_dir'].name})\n"
                 f"attack: {verdict}, {att['target_distance']:.1f} world units from the target", fontsize=8)


def figure(cols: list[list[dict]]):
    """The figure: a column per scenario, a row per job, one legend for all panels below them."""
    plt = agg_pyplot()
    nrows = max(len(c) for c in cols)
    fig, axes = plt.subplots(nrows, len(cols), figsize=(3.6 * len(cols), 3.6 * nrows), squeeze=False)
    for ci, col in enumerate(cols):
        for ri in range(nrows):
            if ri < len(col):
                draw(axes[ri, ci], col[ri])
            else:
                axes[ri, ci].axis("off")
    entries = {}  # every panel's legend entries, once each (a kerb may lie in some panels only)
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            entries.setdefault(label, handle)
    fig.tight_layout()
    handles = list(entries.values())
    fig.legend(handles, list(entries), loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=min(4, 2 * len(cols)),
               fontsize=7, frameon=False, handler_map=legend_handlers(handles))
    return fig


def main(argv=None) -> int:
    ap = figure_parser(__doc__, "an attack run directory", "fig3.png")
    ap.add_argument("--per-scenario", type=int, default=0,
                    help="the first N jobs of each scenario by seed (default 0: every job); the others are named")
    a = ap.parse_args(argv)
    out = figure_out(a, "fig3.png")
    if out is None:
        return 2
    got = loaded(load, a.path, a.allow_missing)
    if got is None:
        return 2
    runs, problems = got
    warn_left_out(problems)
    cols, left_out = select(runs, a.per_scenario)
    refused = too_many_rows(cols)
    if refused:
        print(f"experiments: error: {a.path}: {refused}", file=sys.stderr)
        return 2
    warn_left_out([f"{job_name(r)} (--per-scenario {a.per_scenario})" for r in left_out])
    png, pdf = save_figure(figure(cols), out)
    print(f"wrote {png} and {pdf.name} ({sum(len(c) for c in cols)} panel(s): "
          f"{', '.join(c[0]['metrics']['scenario'] for c in cols)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
