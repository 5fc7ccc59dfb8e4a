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

REQUIRED_KEYS = ("scenario", "seed", "mode", "eps", "T", "attack_loss", "runs")


@dataclass
class Job:
    path: Path
    overrides: dict[str, str]
    metrics: dict | None
    problem: str | None = None


def _split(ov: str) -> tuple[str, str]:
    key, _, value = ov.partition("=")
    return key.lstrip("+~"), value


def swept_values(sweep_dir: Path) -> dict[str, list[str]]:
    """{key: [values]} of the sweep's comma-separated overrides (from multirun.yaml)."""
    f = sweep_dir / "multirun.yaml"
    if not f.is_file():
        return {}
    cfg = yaml.safe_load(f.read_text())
    task = ((cfg or {}).get("hydra") or {}).get("overrides", {}).get("task", []) or []
    out = {}
    for ov in task:
        k, v = _split(ov)
        if "," in v and not v.startswith("["):
            out[k] = v.split(",")
    return out


def load_jobs(sweep_dir: str | Path) -> list[Job]:
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise ArtifactError(f"{sweep_dir}: no such sweep directory")
    jobs = []
    for d in sorted((p for p in sweep_dir.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name)):
        ov_file = d / ".hydra" / "overrides.yaml"
        overrides = dict(_split(o) for o in (yaml.safe_load(ov_file.read_text()) or [])) if ov_file.is_file() else {}
        m, problem = None, None
        mf = d / "metrics.json"
        if not mf.is_file():
            problem = "no metrics.json (failed or unfinished)"
        else:
            try:
                m = json.loads(mf.read_text())
                missing = [k for k in REQUIRED_KEYS if k not in m]
                if missing:
                    problem, m = f"metrics.json lacks {missing}", None
            except json.JSONDecodeError as e:
                problem = f"metrics.json is not valid JSON ({e})"
        jobs.append(Job(d, overrides, m, problem))
    return jobs


def check_complete(sweep_dir: str | Path, jobs: list[Job]) -> list[str]:
    """Problems: jobs without valid metrics, and swept combinations with no job directory."""
    problems = [f"{j.path.name} ({', '.join(f'{k}={v}' for k, v in j.overrides.items())}): {j.problem}"
                for j in jobs if j.problem]
    swept = swept_values(Path(sweep_dir))
    if swept:
        keys = sorted(swept)
        have = {tuple(j.overrides.get(k) for k in keys) for j in jobs}
        for combo in itertools.product(*(swept[k] for k in keys)):
            if combo not in have:
                problems.append("never started: " + ", ".join(f"{k}={v}" for k, v in zip(keys, combo, strict=True)))
    return problems


def finished(sweep_dir: str | Path, allow_missing: bool = False) -> list[Job]:
    """The finished jobs; raises `ArtifactError` listing the missing ones unless `allow_missing`."""
    jobs = load_jobs(sweep_dir)
    if not jobs:
        raise ArtifactError(f"{sweep_dir}: no job directories (is this a Hydra multirun directory?)")
    problems = check_complete(sweep_dir, jobs)
    if problems and not allow_missing:
        raise ArtifactError(f"{sweep_dir}: {len(problems)} job(s) missing or broken: " + "; ".join(problems)
                            + " (re-run the sweep to redo them, or pass --allow-missing)")
    return [j for j in jobs if j.metrics is not None]
