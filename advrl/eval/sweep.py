"""Read a Hydra multirun sweep: which jobs finished (a verified metrics.json), which are missing.

A sweep directory holds `multirun.yaml` (the sweep's overrides) and one numbered directory per
job with `.hydra/overrides.yaml` and, once the job finished, `metrics.json` and `finished.json`.
The expected jobs are the cartesian product of the swept values, so a job that never started is
reported too. Aggregations refuse to average silently over fewer jobs than expected.

Nothing read is trusted: a job's result counts only when its `finished.json` names it with its
sha256 (a hand-edited or truncated result does not), it parses as a JSON object and it holds
every key the readers use (`ATTACK_SCHEMA`), each number finite, and the settings it records
(`RECORDED_SETTINGS`: eps, T, seed, ...) are the ones its job was run with (its overrides and
its `config.yaml`): another job's result copied into a job's directory does not count for it.
Any other job is named with the reason (the file and what is wrong with it); two job
directories with the same overrides (a job copied, a sweep run twice into one directory) are
refused by name; a malformed `multirun.yaml` too.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass
from pathlib import Path

from advrl.config.schema import MODE_SETTINGS
from advrl.io import ArtifactError, read_json_object
from advrl.io.hydra_sweep import read_yaml, sweep_grid
from advrl.io.results import check_schema, lookup, read_result

# What the readers (experiments/*.py) take from an attack job's metrics.json: key -> kind
# (advrl.io.results.KINDS; every number must be finite).
ATTACK_SCHEMA = {
    "scenario": "str", "seed": "int", "mode": "str", "eps": "number", "T": "int", "attack_loss": "number",
    "runs.benign.target_distance": "number",
    "runs.random.target_distance": "number", "runs.random.actions_error": "number",
    "runs.random.value_change_pct": "number", "runs.random.success_rate": "number",
    "runs.attack.target_distance": "number", "runs.attack.actions_error": "number",
    "runs.attack.value_change_pct": "number", "runs.attack.attack_loss": "number", "runs.attack.success": "bool",
    "runs_composite.attack.target_distance": "number", "runs_composite.attack.success": "bool",
    "margin.succeeded": "int", "margin.n": "int",
}
# Its top-level keys: what `skip_finished` checks a stored metrics.json for (advrl/run.py).
REQUIRED_KEYS = tuple(dict.fromkeys(k.split(".")[0] for k in ATTACK_SCHEMA))
# What a job's result records of the config that made it: {result file: {config key: the result's
# key}}. A job's own value of such a key (its override, else its config.yaml) must be the recorded
# one: a result made by another job (copied into this job's directory) is not this job's.
RECORDED_SETTINGS = {
    "metrics.json": {"scenario.kind": "scenario", "scenario.seed": "seed", "seed": "attack_seed", "attack.mode": "mode",
                     "attack.objective": "objective", "attack.eps": "eps", "attack.T": "T",
                     "attack.iterations": "iterations", "policy": "policy", "policy.name": "policy",
                     "env.action_repeat": "action_repeat", "eval.renderer": "eval_renderer",
                     "attack.eot.samples": "eot.samples", "attack.imagination": "imagination"},
    "robustness.json": {"robustness.run_dir": "attack_run"},
}
PATH_SETTINGS = ("robustness.run_dir",)  # compared as paths (`~` expanded)
# An attack job whose seed has no feasible scenario of its kind writes this instead of metrics.json
# (the scenario, seed, setting and the finder's reason): the benchmark leaves such seeds out and
# names them; the tables, which need every scenario they name, report them as missing.
NO_SCENARIO = "no_scenario.json"
NO_SCENARIO_SCHEMA = {"scenario": "str", "seed": "int", "eps": "number", "T": "int"}


def write_no_scenario(run_dir: Path, cfg, reason: str) -> None:
    """Record in `run_dir` that the attack `cfg` (the typed `Config`) names has no feasible scenario."""
    from advrl.io import atomic_write_json

    s, a = cfg.scenario, cfg.attack
    atomic_write_json(Path(run_dir) / NO_SCENARIO, {
        "scenario": s.kind, "seed": s.seed, "attack_seed": cfg.seed, "policy": cfg.policy.name, "mode": a.mode, "objective": a.objective,
        "eps": a.eps, "T": a.T, "iterations": a.iterations,
        # the rest of the setting metrics.json records, so that the aggregate files the seed under it
        "eot": a.eot.record(),
        "stop": a.stop.record(),
        "reason": reason})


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


# --- sweeps with Hydra's own override grammar (range(), sweeper params): `sweep_grid` ----------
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


def read_overrides(job_dir: Path) -> dict[str, str]:
    """{key: value} of a job's `.hydra/overrides.yaml`; `ArtifactError` naming it when malformed."""
    f = job_dir / ".hydra" / "overrides.yaml"
    if not f.is_file():
        raise ArtifactError(f"{f}: not found (the job never started, or not under advrl.run)")
    overrides = read_yaml(f)
    if overrides is None:
        return {}
    if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
        raise ArtifactError(f"{f}: not a list of overrides (key=value strings)")
    return dict(_split(o) for o in overrides)


def read_job_result(job_dir: Path, name: str, schema: dict[str, str]) -> dict:
    """The job's result `name`, verified (`advrl.io.results.read_result`) and checked against `schema`."""
    result, _ = read_result(job_dir, name)
    check_schema(result, schema, job_dir / name)
    return result


@functools.cache
def _override_parser():
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return OverridesParser.create()


def _setting_value(override: str):
    """The value of one `key=value` override as Hydra parses it (the text itself when it does not parse)."""
    try:
        return _override_parser().parse_override(override).value()
    except Exception:  # noqa: BLE001  (Hydra's grammar errors have no common type)
        return _split(override)[1]


def _same_setting(key: str, recorded, wanted) -> bool:
    """Whether a result's recorded value of config `key` is the job's `wanted` one (numbers by
    value, paths with `~` expanded)."""
    if key in PATH_SETTINGS and isinstance(recorded, str) and isinstance(wanted, str):
        return Path(recorded).expanduser() == Path(wanted).expanduser()
    if isinstance(recorded, bool) or isinstance(wanted, bool):
        return recorded is wanted
    if isinstance(recorded, (int, float)) and isinstance(wanted, (int, float)):
        return float(recorded) == float(wanted)
    return recorded == wanted


def job_settings(job_dir: Path, keys) -> list[tuple[str, object, str]]:
    """[(config key, the job's value, where it is set)] for the `keys` the job sets: its
    overrides (`.hydra/overrides.yaml`), then its resolved `config.yaml` when there is one;
    `ArtifactError` naming a file that is not readable."""
    keys = set(keys)
    f = job_dir / ".hydra" / "overrides.yaml"
    out = []
    for ov in (read_yaml(f) or []) if f.is_file() else []:
        key = _split(str(ov))[0]
        if key in keys:
            out.append((key, _setting_value(str(ov)), f"override {ov}"))
    config = job_dir / "config.yaml"
    if config.is_file():
        resolved = read_yaml(config)
        for key in sorted(keys):
            try:
                value = lookup(resolved, key)
            except KeyError:
                continue
            # null: the run resolves it (attack.T from attack.horizon_s) and its result records the value
            if value is not None and not isinstance(value, (dict, list)):
                out.append((key, value, f"{config.name} {key}={value!r}"))
    return out


def not_this_jobs(job_dir: Path, name: str, result: dict) -> str | None:
    """Why the result `name` in `job_dir` was made by another job (a setting it records, by
    `RECORDED_SETTINGS`, is not the job's own), or None."""
    recorded = RECORDED_SETTINGS.get(name, {})
    for key, wanted, where in job_settings(job_dir, recorded):
        try:
            value = lookup(result, recorded[key])
        except KeyError:
            continue  # a result from before it recorded that setting
        if value is None and key in MODE_SETTINGS:
            continue  # recorded as null where the job's methods do not read it (attack.imagination in closed loop)
        if not _same_setting(key, value, wanted):
            return (f"{job_dir / name} records {recorded[key]}={value!r}, but this job has {where}: another job's "
                    f"result (copied into this directory?); re-run the job")
    return None


def _infeasible(job_dir: Path) -> dict | None:
    """The job's `NO_SCENARIO` record, or None (none, unreadable, or lacking what the benchmark reads)."""
    if not (job_dir / NO_SCENARIO).is_file():
        return None
    try:
        record = read_json_object(job_dir / NO_SCENARIO)
        check_schema(record, NO_SCENARIO_SCHEMA, job_dir / NO_SCENARIO)
    except ArtifactError:
        return None
    return record


def load_job_results(sweep_dir: str | Path, name: str = "metrics.json",
                     schema: dict[str, str] = ATTACK_SCHEMA) -> list[Job]:
    """Every numbered job directory of the sweep with its JSON result file (metrics.json,
    robustness.json, ...) verified and checked against `schema`, or the reason it is unusable.
    Two job directories with the same overrides: `ArtifactError` naming both."""
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise ArtifactError(f"{sweep_dir}: no such sweep directory")
    jobs, seen = [], {}
    for d in sorted((p for p in sweep_dir.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name)):
        m, problem, infeasible = None, None, None
        try:
            overrides = read_overrides(d)
        except ArtifactError as e:
            overrides, problem = {}, str(e)
        else:
            same = seen.setdefault(tuple(sorted(overrides.items())), d)
            if same != d:
                raise ArtifactError(f"{d} and {same} are the same job ({', '.join(f'{k}={v}' for k, v in overrides.items())}):"
                                    f" the job twice in one sweep (copied, or the sweep run twice into this directory); "
                                    f"remove one")
        if problem is None and not (d / name).is_file():
            problem = f"no {name} (failed or unfinished)"
            infeasible = _infeasible(d)
            if infeasible is not None:
                problem = f"no feasible scenario ({infeasible.get('reason', '?')})"
        elif problem is None:
            try:
                m = read_job_result(d, name, schema)
                problem = not_this_jobs(d, name, m)
            except ArtifactError as e:
                problem = str(e)
            if problem is not None:
                m = None
        jobs.append(Job(d, overrides, m, problem, infeasible))
    return jobs


def finished_results(sweep_dir: str | Path, allow_missing: bool = False, name: str = "metrics.json",
                     schema: dict[str, str] = ATTACK_SCHEMA) -> tuple[list[Job], list[str]]:
    """(finished jobs, problems) with `missing_jobs`; raises `ArtifactError` listing the problems
    unless `allow_missing` (then the caller reports them beside its aggregate)."""
    jobs = load_job_results(sweep_dir, name, schema)
    if not jobs:
        raise ArtifactError(f"{sweep_dir}: no job directories (is this a Hydra multirun directory?)")
    problems = missing_jobs(sweep_dir, jobs)
    if problems and not allow_missing:
        raise ArtifactError(f"{sweep_dir}: {len(problems)} job(s) missing or broken: " + "; ".join(problems)
                            + " (re-run the sweep to redo them, or pass --allow-missing)")
    return [j for j in jobs if j.metrics is not None], problems
