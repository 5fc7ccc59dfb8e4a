"""Read a Hydra multirun sweep: which jobs finished (a valid metrics.json), which are missing.

A sweep directory holds `multirun.yaml` (the sweep's overrides) and one numbered directory per
job with `.hydra/overrides.yaml` and, once the job finished, `metrics.json`. The expected jobs
are the cartesian product of the swept values, so a job that never started is reported too.
Aggregations refuse to average silently over fewer jobs than expected.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import yaml

from advrl.io import ArtifactError

REQUIRED_KEYS = ("scenario", "seed", "mode", "eps", "T", "attack_loss", "runs", "runs_composite", "margin")
# An attack job whose seed has no feasible scenario of its kind writes this instead of metrics.json
# (the scenario, seed, setting and the finder's reason): the benchmark leaves such seeds out and
# names them; the tables, which need every scenario they name, report them as missing.
NO_SCENARIO = "no_scenario.json"


@dataclass
class Job:
    path: Path
    overrides: dict[str, str]
    metrics: dict | None
    problem: str | None = None
    infeasible: dict | None = None  # the NO_SCENARIO record, when the seed had no feasible scenario


def _split(ov: str) -> tuple[str, str]:
    key, _, value = ov.partition("=")
    return key.lstrip("+~"), value


def finished(sweep_dir: str | Path, allow_missing: bool = False) -> list[Job]:
    """The finished jobs' metrics.json; raises `ArtifactError` listing the missing or broken jobs
    (and swept combinations that never started) unless `allow_missing`."""
    return finished_results(sweep_dir, allow_missing)[0]


# --- sweeps with Hydra's own override grammar (range(), sweeper params) -------------------------
def sweep_grid(sweep_dir: str | Path) -> dict[str, list[str]]:
    """{key: [values]} of everything the sweep swept, expanded as Hydra's basic sweeper does.

    It reads `hydra.sweeper.params` (e.g. a `+experiment` file's `scenario.seed: range(100,112)`) and the command line, and
    expands every sweep with Hydra's override parser (`range()`, `choice()`, quoted values).
    A later single-valued override of a swept key (the command line after the params) ends
    that key's sweep, as in Hydra.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    f = Path(sweep_dir) / "multirun.yaml"
    if not f.is_file():
        return {}
    hcfg = (yaml.safe_load(f.read_text()) or {}).get("hydra") or {}
    params = ((hcfg.get("sweeper") or {}).get("params") or {})
    task = (hcfg.get("overrides") or {}).get("task", []) or []
    parser = OverridesParser.create()
    grid: dict[str, list[str]] = {}
    for ov in [f"{k}={v}" for k, v in params.items()] + list(task):
        try:
            o = parser.parse_override(ov)
        except Exception as e:  # a sweep Hydra itself could not have run
            raise ArtifactError(f"{f}: cannot parse the sweep override {ov!r} ({str(e).splitlines()[0]})") from None
        key = o.key_or_group if o.package is None else f"{o.key_or_group}@{o.package}"
        if o.is_sweep_override() and o.is_discrete_sweep():
            grid[key] = list(o.sweep_string_iterator())
        else:
            grid.pop(key, None)
    return grid


def missing_jobs(sweep_dir: str | Path, jobs: list[Job], infeasible_ok: bool = False) -> list[str]:
    """Problems: jobs without a valid result, and combinations of `sweep_grid` (sweeper params
    included) with no job directory; a job is named by its swept values (all its overrides when nothing was swept).
    With `infeasible_ok`, a job that recorded no feasible scenario (`NO_SCENARIO`) is not a problem."""
    grid = sweep_grid(sweep_dir)

    def name(j: Job) -> str:
        items = [(k, j.overrides.get(k)) for k in sorted(grid)] if grid else list(j.overrides.items())
        return f"{j.path.name} ({', '.join(f'{k}={v}' for k, v in items)})"

    problems = [f"{name(j)}: {j.problem}" for j in jobs if j.problem and not (infeasible_ok and j.infeasible)]
    if grid:
        keys = sorted(grid)
        have = {tuple(j.overrides.get(k) for k in keys) for j in jobs}
        for combo in itertools.product(*(grid[k] for k in keys)):
            if combo not in have:
                problems.append("never started: " + ", ".join(f"{k}={v}" for k, v in zip(keys, combo, strict=True)))
    return problems


def load_job_results(sweep_dir: str | Path, name: str = "metrics.json",
                     required: tuple[str, ...] = REQUIRED_KEYS) -> list[Job]:
    """Every numbered job directory of the sweep with its JSON result file (metrics.json,
    robustness.json, ...) parsed and checked for the required keys, or the reason it is unusable."""
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise ArtifactError(f"{sweep_dir}: no such sweep directory")
    jobs = []
    for d in sorted((p for p in sweep_dir.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name)):
        ov_file = d / ".hydra" / "overrides.yaml"
        overrides = dict(_split(o) for o in (yaml.safe_load(ov_file.read_text()) or [])) if ov_file.is_file() else {}
        m, problem, infeasible = None, None, None
        rf = d / name
        if not rf.is_file():
            problem = f"no {name} (failed or unfinished)"
            try:
                infeasible = json.loads((d / NO_SCENARIO).read_text()) if (d / NO_SCENARIO).is_file() else None
                if not isinstance(infeasible, dict):
                    infeasible = None
            except (OSError, json.JSONDecodeError):
                infeasible = None
            if infeasible is not None:
                problem = f"no feasible scenario ({infeasible.get('reason', '?')})"
        else:
            try:
                m = json.loads(rf.read_text())
                missing = [k for k in required if k not in m]
                if missing:
                    problem, m = f"{name} lacks {missing}", None
            except json.JSONDecodeError as e:
                problem = f"{name} is not valid JSON ({e})"
        jobs.append(Job(d, overrides, m, problem, infeasible))
    return jobs


def finished_results(sweep_dir: str | Path, allow_missing: bool = False, name: str = "metrics.json",
                     required: tuple[str, ...] = REQUIRED_KEYS) -> tuple[list[Job], list[str]]:
    """(finished jobs, problems) with `missing_jobs`; raises `ArtifactError` listing the problems
    unless `allow_missing` (then the caller reports them beside its aggregate)."""
    jobs = load_job_results(sweep_dir, name, required)
    if not jobs:
        raise ArtifactError(f"{sweep_dir}: no job directories (is this a Hydra multirun directory?)")
    problems = missing_jobs(sweep_dir, jobs)
    if problems and not allow_missing:
        raise ArtifactError(f"{sweep_dir}: {len(problems)} job(s) missing or broken: " + "; ".join(problems)
                            + " (re-run the sweep to redo them, or pass --allow-missing)")
    return [j for j in jobs if j.metrics is not None], problems
