"""Results of fabricated jobs written as `python -m advrl.run` leaves them: the result file, then
`finished.json` naming it with its sha256 (the readers take nothing else)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

from advrl.eval.sweep import ATTACK_SCHEMA
from advrl.io.results import FINISHED, write_finished

DEFAULTS = {"number": 0.0, "int": 0, "bool": False, "str": "-", "any": None}


def complete(metrics: dict, schema: dict = ATTACK_SCHEMA) -> dict:
    """`metrics` with every key of `schema` it lacks set to a plain value of its kind."""
    out = copy.deepcopy(metrics)
    for key, kind in schema.items():
        *parents, leaf = key.split(".")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node.setdefault(leaf, DEFAULTS[kind])
    return out


def write_result(job_dir: Path, result: dict, name: str = "metrics.json", schema: dict | None = ATTACK_SCHEMA) -> Path:
    """Write `result` (completed to `schema`) and its finished record into `job_dir`; returns the result file."""
    job_dir.mkdir(parents=True, exist_ok=True)
    path = job_dir / name
    path.write_text(json.dumps(complete(result, schema) if schema else result))
    write_finished(job_dir, "attack" if name == "metrics.json" else "robustness", name, "0" * 64, {})
    return path


__all__ = ["FINISHED", "complete", "write_result"]
