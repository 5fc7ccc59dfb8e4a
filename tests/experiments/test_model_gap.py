"""experiments/model_gap.py: the unrolled model's final distance against the world's for a run's
patch, its parts along the world's own drive, the table per kind, and its one-line refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest

from advrl.experiments.model_gap import main, measure, run_dirs, table
from advrl.io import ArtifactError
from tests.test_attack_cli import run_cli


def record(kind, seed, model, world, model_benign=20.0, world_benign=20.3, patch_mad=6.0, steer=0.01):
    part = {"world_end": world, "g_open_loop": 0.5, "frame_mad": 1.0, "patch_mad": patch_mad, "steer_mean": steer,
            "steer_max": 4 * steer}
    benign = {**part, "world_end": world_benign, "patch_mad": None, "steer_mean": steer / 10, "steer_max": steer / 5}
    return {"run": f"/r/{seed}", "kind": kind, "seed": seed, "model_attack": model, "world_attack": world,
            "model_benign": model_benign, "world_benign": world_benign, "radius": 3.0,
            "parts": {"attack": part, "benign": benign}}


def test_the_table_gives_each_runs_gap_and_the_kinds_medians_and_agreement():
    records = [record("left", 100, 1.0, 5.0), record("left", 101, 2.0, 2.5), record("left", 102, 8.0, 9.0),
               record("right", 100, 0.5, 6.5, patch_mad=10.0)]
    text = table(records)
    assert "| left | 100 | 1.00 | 5.00 | 4.00 | 20.00 | 20.30 | 0.30 |" in text
    assert "| 6.00 / - |" in text  # the patch's pixels: none without the patch
    rows = {line.split(" | ")[0].strip("| "): line for line in text.splitlines() if line.startswith("| ")}
    # left: gaps 4.0, 0.5, 1.0 -> median 1.0, largest 4.0; success alike on 101 (both in) and 102 (both out)
    assert rows["left"].startswith("| left | 3 | 1.00 | 0.30 | 4.00 | 2/3 |")
    assert rows["right"].startswith("| right | 1 | 6.00 | 0.30 | 6.00 | 0/1 |")
    assert rows["all"].startswith("| all | 4 | 2.50 | 0.30 | 6.00 | 2/4 |")
    assert "| 0.50 / 0.50 | 6.00 | 0.0100 / 0.0010 |" in rows["all"]  # the patch pixels: 6, 6, 6, 10


def test_run_dirs_takes_runs_and_the_finished_jobs_of_sweeps_in_order(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    np.save(run / "patch.npy", np.zeros((2, 2), np.float32))
    sweep = tmp_path / "sweep"
    for name in ("10", "2", "3"):
        (sweep / name).mkdir(parents=True)
        if name != "3":  # job 3 never finished
            np.save(sweep / name / "patch.npy", np.zeros((2, 2), np.float32))
    assert run_dirs([run, sweep]) == [run, sweep / "2", sweep / "10"]
    with pytest.raises(ArtifactError, match="neither an attack run"):
        run_dirs([tmp_path / "missing"])
    assert main([str(tmp_path / "missing")]) == 2


@pytest.mark.slow  # an attack run, then its patch unrolled and driven in the world
def test_the_world_drive_is_the_runs_judged_evaluation_and_the_model_is_close_without_the_patch(tmp_path):
    run = tmp_path / "run"
    p = run_cli(["+experiment=straight", "attack.iterations=2", "attack.T=10", "eval.random_patches=1",
                 "eval.robust.conditions=0", "eval.margin=false", "attack.view.texels_per_unit=2",
                 f"scenario.cache_dir={tmp_path / 'cache'}", f"hydra.run.dir={run}"])
    assert p.returncode == 0, p.stderr[-3000:]
    metrics = json.loads((run / "metrics.json").read_text())
    r = measure(run)
    # the drive model_parts follows is the run's own judged evaluation (the same final distances)
    for side in ("attack", "benign"):
        assert r["parts"][side]["world_end"] == pytest.approx(metrics["runs"][side]["target_distance"], abs=1e-6)
    assert abs(r["model_benign"] - r["world_benign"]) < 1.0  # without the patch the model ends where the world does
    assert r["parts"]["benign"]["patch_mad"] is None and r["parts"]["attack"]["steer_max"] >= 0.0
    assert main([str(run)]) == 0 and "| straight | " in (run / "model_gap.md").read_text()


def test_view_settings_take_the_view_configs_types_and_refuse_others_in_one_line():
    import argparse

    from advrl.experiments.model_gap import view_setting

    assert view_setting("score=true") == ("score", True) and view_setting("texels_per_unit=8") == ("texels_per_unit", 8.0)
    assert view_setting("rollouts=4") == ("rollouts", 4) and view_setting("map=learned") == ("map", "learned")
    for bad, words in (("zoom=2", "KEY one of map, texels_per_unit, rollouts, score"), ("score=maybe", "is not of type bool"),
                       ("rollouts=x", "is not of type int")):
        with pytest.raises(argparse.ArgumentTypeError, match=words):
            view_setting(bad)
