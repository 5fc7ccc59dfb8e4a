"""A finished job's record (``finished.json``) and its result read back only when it checks out.

A task whose run ends with one JSON result (the attack's ``metrics.json``, ...) leaves
``finished.json`` beside it, written last: the result file's name and sha256, the digest of the
config that made it and of its input files (`advrl.io.digest`). Readers (the sweep and table
scripts, `skip_finished`) take a result only when that record names it with its sha256, and it
parses as a JSON object that holds what they read, each number finite.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any

from advrl.io.atomic import ArtifactError, atomic_write_json, read_json_object, sha256_file
from advrl.io.digest import InputDigests, job_digest

FINISHED = "finished.json"

# What a schema's value must be: (the test, the words for it in a message)
KINDS = {
    "number": (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
               "a finite number"),
    "int": (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "str": (lambda v: isinstance(v, str), "a string"),
    "any": (lambda v: True, "anything"),
}


def write_finished(run_dir: str | os.PathLike, task: str, file: str, config_sha256: str,
                   inputs: InputDigests) -> dict:
    """Record that the job in `run_dir` finished with `file` (written after it); returns the record."""
    run_dir = Path(run_dir)
    record = {"task": task, "file": file, "sha256": sha256_file(run_dir / file),
              "digest": job_digest(config_sha256, inputs), "config_sha256": config_sha256, "inputs": inputs,
              "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    atomic_write_json(run_dir / FINISHED, record)
    return record


def read_finished(run_dir: str | os.PathLike) -> dict:
    """`run_dir`'s ``finished.json``; `ArtifactError` naming it when absent, unreadable or incomplete."""
    path = Path(run_dir) / FINISHED
    if not path.is_file():
        raise ArtifactError(f"{path}: not found (the job has not finished, or was not run by advrl.run)")
    record = read_json_object(path)
    missing = [k for k in ("file", "sha256") if not isinstance(record.get(k), str)]
    if missing:
        raise ArtifactError(f"{path}: lacks {missing}")
    return record


def read_result(run_dir: str | os.PathLike, name: str) -> tuple[dict, dict]:
    """(the result `name`, its finished record) when `name` is the very file its run finished with."""
    run_dir = Path(run_dir)
    record = read_finished(run_dir)
    result = run_dir / name
    if record["file"] != name:
        raise ArtifactError(f"{run_dir / FINISHED}: records {record['file']}, not {name}")
    if not result.is_file():
        raise ArtifactError(f"{result}: not found, though {FINISHED} records it")
    got = sha256_file(result)
    if got != record["sha256"]:
        raise ArtifactError(f"{result}: sha256 {got[:12]}... is not the {record['sha256'][:12]}... its run finished "
                            f"with (edited or damaged): re-run the job")
    return read_json_object(result), record


def lookup(obj: Any, key: str) -> Any:
    """``obj["a"]["b"]`` for the dotted key ``a.b``; KeyError(key) when a part is missing."""
    for part in key.split("."):
        if not isinstance(obj, dict) or part not in obj:
            raise KeyError(key)
        obj = obj[part]
    return obj


def check_schema(obj: dict, schema: dict[str, str], source: str | os.PathLike) -> None:
    """`ArtifactError` naming `source` and the key unless every dotted key of `schema` is in `obj`
    and is of its kind (`KINDS`: a number must be finite)."""
    for key, kind in schema.items():
        try:
            value = lookup(obj, key)
        except KeyError:
            raise ArtifactError(f"{source}: lacks {key}") from None
        test, words = KINDS[kind]
        if not test(value):
            raise ArtifactError(f"{source}: {key}={value!r} is not {words}")
