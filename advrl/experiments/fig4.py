"""Fig. 4 of the paper (robustness to the patch's placement), re-plotted from robustness.json only.

    # one attack run, then its robustness grid (task=robustness), then the figure
    python -m advrl.run +experiment=straight
    python -m advrl.run task=robustness robustness.run_dir=outputs/runs/<date>/<time>_attack
    python experiments/fig4.py outputs/runs/<date>/<time>_robustness

    # several attack runs at once (a sweep of task=robustness): one row of heatmaps per job
    python -m advrl.run -m task=robustness robustness.run_dir=<run a>,<run b>,<run c>
    python experiments/fig4.py outputs/multirun/<date>/<time>_robustness

Writes fig4.png (300 dpi) and fig4.pdf into the directory given (or --out) and prints where. In a sweep directory, jobs
without a valid robustness.json are refused (the message lists them) unless --allow-missing.
"""

from __future__ import annotations

import sys
from pathlib import Path

from advrl.eval import placement_grid as rb
from advrl.eval.sweep import finished_results, read_job_result
from advrl.experiments import figure_out, figure_parser, loaded, warn_left_out
from advrl.io import ArtifactError

FILE = "robustness.json"
SCHEMA = {key: "any" for key in rb.REQUIRED}  # the grids are checked by `rb.check`


def load(path: Path, allow_missing: bool = False) -> tuple[list[dict], list[str], list[str]]:
    """(datasets, their titles, problems) from a robustness run directory or a sweep of them."""
    if (path / FILE).is_file():
        data = read_job_result(path, FILE, SCHEMA)
        return [rb.check(data, path / FILE)], [rb.title(data)], []
    if not path.is_dir():
        raise ArtifactError(f"{path}: no such directory")
    jobs, problems = finished_results(path, allow_missing, name=FILE, schema=SCHEMA)
    if not jobs:
        raise ArtifactError(f"{path}: no {FILE} in it or in any job directory under it")
    datasets = [rb.check(j.metrics, j.path / FILE) for j in jobs]
    return datasets, [f"job {j.path.name}: {rb.title(d)}" for j, d in zip(jobs, datasets, strict=True)], problems


def main(argv=None) -> int:
    a = figure_parser(__doc__, "a task=robustness run directory", "fig4.png").parse_args(argv)
    out = figure_out(a, "fig4.png")
    if out is None:
        return 2
    got = loaded(load, a.path, a.allow_missing)
    if got is None:
        return 2
    datasets, titles, problems = got
    warn_left_out(problems)
    png, pdf = rb.save_png(out, datasets, titles)
    print(f"wrote {png} and {pdf.name} ({len(datasets)} robustness grid(s))")
    return 0


if __name__ == "__main__":
    sys.exit(main())
