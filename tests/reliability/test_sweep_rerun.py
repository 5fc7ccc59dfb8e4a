"""A sweep re-run into the same sweep directory skips its finished jobs and redoes the broken ones."""

from __future__ import annotations

import json
import os

import pytest

from tests.reliability.conftest import tiny_attack
from tests.reliability.helpers import run_cli

pytestmark = pytest.mark.slow


def numbers(path):
    m = json.loads(path.read_text())
    m.pop("timing")
    return m


def test_rerun_sweep_skips_finished_jobs_and_redoes_broken_ones(tmp_path, tiny_world):
    sweep, cache = tmp_path / "sweep", tmp_path / "cache"
    args = ["-m", *tiny_attack(tiny_world, cache, "attack.eps=0.3,0.6,0.9"), f"hydra.sweep.dir={sweep}"]
    p = run_cli(args)
    assert p.returncode == 0, p.stderr[-3000:]
    jobs = [sweep / str(i) for i in range(3)]
    first = [numbers(j / "metrics.json") for j in jobs]
    assert [m["eps"] for m in first] == [0.3, 0.6, 0.9]
    mtimes = [os.stat(j / "metrics.json").st_mtime_ns for j in jobs]
    good = (jobs[0] / "metrics.json").read_bytes()
    # job 1: truncated (a disk that filled up under another tool, a bad copy); job 2: edited by hand
    m1 = jobs[1] / "metrics.json"
    m1.write_bytes(m1.read_bytes()[:100])
    m2 = json.loads((jobs[2] / "metrics.json").read_text())
    m2["runs"]["attack"]["success"] = not m2["runs"]["attack"]["success"]
    (jobs[2] / "metrics.json").write_text(json.dumps(m2))
    mtimes[1:] = [os.stat(j / "metrics.json").st_mtime_ns for j in jobs[1:]]

    p = run_cli(args)
    assert p.returncode == 0, p.stderr[-3000:]
    out = p.stdout + p.stderr + "".join((j / "run.log").read_text() for j in jobs if (j / "run.log").is_file())
    assert f"already finished: {jobs[0] / 'metrics.json'}" in out
    assert f"already finished: {jobs[1] / 'metrics.json'}" not in out
    assert f"already finished: {jobs[2] / 'metrics.json'}" not in out
    # the good job was not touched; the broken ones were redone, with the same numbers as the first time
    assert os.stat(jobs[0] / "metrics.json").st_mtime_ns == mtimes[0]
    assert (jobs[0] / "metrics.json").read_bytes() == good
    for i in (1, 2):
        assert os.stat(jobs[i] / "metrics.json").st_mtime_ns != mtimes[i], i
        assert numbers(jobs[i] / "metrics.json") == first[i], i

    # The same job directory with another config (more iterations) is redone, not returned.
    p = run_cli([*tiny_attack(tiny_world, cache, "attack.eps=0.3", "attack.iterations=3"),
                 f"hydra.run.dir={jobs[0]}"])
    assert p.returncode == 0, p.stderr[-3000:]
    assert "already finished" not in p.stdout + p.stderr
    assert numbers(jobs[0] / "metrics.json")["iterations"] == 3
