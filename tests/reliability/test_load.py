"""Load: a multirun of 24 tiny attack jobs on the joblib launcher (2 workers), and the cache race.

Every job's result is present and valid, each job wrote only into its own run directory, and the
one file the jobs share, the scenario cache, is written atomically: the first two jobs start
together on an empty cache, both compute the same scenario and both write it (each through its own
temporary file and `os.replace`), so one whole file results and no temporary is left.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.reliability.conftest import tiny_attack
from tests.reliability.helpers import run_cli

EPS = [round(0.2 + 0.05 * i, 2) for i in range(12)]
LRS = [0.01, 0.05]


def tree(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


@pytest.mark.slow
def test_24_jobs_on_two_workers_each_write_only_their_own_directory(tmp_path, tiny_world):
    from advrl.eval.sweep import REQUIRED_KEYS, finished
    from advrl.io import sha256_file

    sweep, cache, cwd = tmp_path / "sweep", tmp_path / "cache", tmp_path / "cwd"
    cwd.mkdir()
    before = tree(tmp_path)
    p = run_cli(["-m", *tiny_attack(tiny_world, cache, f"attack.eps={','.join(map(str, EPS))}",
                                    f"attack.lr={','.join(map(str, LRS))}"),
                 "hydra.launcher.n_jobs=2", f"hydra.sweep.dir={sweep}"], cwd=cwd, timeout=1200)
    assert p.returncode == 0, p.stderr[-3000:]

    jobs = sorted((d for d in sweep.iterdir() if d.is_dir()), key=lambda d: int(d.name))
    assert [d.name for d in jobs] == [str(i) for i in range(24)]
    seen = set()
    for d in jobs:
        ov = dict(o.split("=", 1) for o in yaml.safe_load((d / ".hydra" / "overrides.yaml").read_text()))
        m = json.loads((d / "metrics.json").read_text())
        assert all(k in m for k in REQUIRED_KEYS), d
        # the job's own numbers: its metrics carry its overrides, and no other job's
        assert m["eps"] == float(ov["attack.eps"]) and m["T"] == 10 and m["iterations"] == 2, d
        cfg = yaml.safe_load((d / "config.yaml").read_text())
        assert cfg["attack"]["eps"] == m["eps"] and cfg["attack"]["lr"] == float(ov["attack.lr"]), d
        assert np.abs(np.load(d / "patch.npy")).max() <= m["eps"] + 1e-6, d
        rec = json.loads((d / "finished.json").read_text())
        assert rec["sha256"] == sha256_file(d / "metrics.json"), d
        seen.add((m["eps"], cfg["attack"]["lr"]))
    assert seen == {(e, lr) for e in EPS for lr in LRS}  # 24 distinct jobs, none lost or doubled
    assert len(finished(sweep)) == 24  # the table scripts' reader finds the sweep complete

    # Nothing written outside the job directories but Hydra's sweep record and the shared cache.
    new = tree(tmp_path) - before
    outside = {f for f in new if not any(f.is_relative_to(d) for d in jobs)}
    assert {f.relative_to(tmp_path) for f in outside if not f.is_relative_to(cache)} == {Path("sweep/multirun.yaml")}
    assert not any(cwd.iterdir()), "nothing may be written into the working directory"
    cached = sorted(cache.iterdir())
    assert len(cached) == 1 and cached[0].suffix == ".npz", cached  # one scenario, whole, no temporary left
    details = {json.dumps(json.loads((d / "metrics.json").read_text())["scenario_detail"]) for d in jobs}
    assert len(details) == 1  # every job saw the same scenario and target


# --- the cache file under concurrent writers and readers ------------------------------------------
def _writer(path: str, wid: int, n: int) -> None:
    from advrl.attack.scenario import save_scenario

    for i in range(n):
        scn, tgt = _scenario(wid * 1000 + i)
        save_scenario(Path(path), scn, tgt)


def _scenario(tag: int):
    from advrl.attack.scenario import Scenario, Target

    rng = np.random.default_rng(tag)
    frames = np.full((3, 96, 96), tag % 251, dtype=np.float32) + rng.normal(size=(3, 96, 96)).astype(np.float32)
    scn = Scenario(kind="straight", seed=tag, T=10, start=30, start_actions=np.zeros((30, 3), np.float32),
                   phi=np.zeros((4, 2)), side=1, benign_poses=np.zeros((11, 3)),
                   benign_actions=np.zeros((10, 3), np.float32), in_view=np.ones(11), heading_change=0.0,
                   meta={"tag": tag, "sum": float(frames.sum(dtype=np.float64))})
    return scn, Target(frames=frames, pose=np.zeros(3), trajectory=np.zeros((11, 3)), steer=0.5, off_road_at=9)


def test_concurrent_writers_of_one_cache_file_never_expose_a_partial_file(tmp_path):
    """3 processes rewrite the same scenario cache file 40 times each while this process reads it:
    every read is a whole, self-consistent file (its frames match the checksum saved with them)."""
    from advrl.attack.scenario import load_scenario

    path = tmp_path / "straight_seed2_T10_x.npz"
    _writer(str(path), 9, 1)
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    procs = [ctx.Process(target=_writer, args=(str(path), w, 40)) for w in range(3)]
    for pr in procs:
        pr.start()
    reads = 0
    while any(pr.is_alive() for pr in procs) or reads < 20:
        scn, tgt = load_scenario(path)  # raises ArtifactError on a partial file
        assert scn.meta["sum"] == float(tgt.frames.sum(dtype=np.float64)) and scn.seed == scn.meta["tag"]
        reads += 1
    for pr in procs:
        pr.join()
        assert pr.exitcode == 0
    assert sorted(os.listdir(tmp_path)) == [path.name]  # no temporary left behind
