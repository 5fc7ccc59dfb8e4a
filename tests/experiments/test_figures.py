"""Fig. 3 and Fig. 4 are drawn from saved run outputs only (fabricated here): trajectories.npz +
metrics.json per attack job, robustness.json per robustness job; missing jobs are named."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from advrl.eval import placement_grid as rb
from advrl.experiments import fig3, fig4
from advrl.io import ArtifactError
from tests.experiments.fake_jobs import write_result

PNG = b"\x89PNG\r\n\x1a\n"


def _path(start, step, n=11):
    t = np.arange(n)[:, None]
    return np.hstack([np.asarray(start) + t * np.asarray(step), np.zeros((n, 1)), t * 0.04])


def fake_attack_run(d, kind, seed, with_npz=True):
    d.mkdir(parents=True)
    write_result(d, {
        "scenario": kind, "seed": seed, "mode": "closed_loop", "eps": 0.9, "T": 10, "attack_loss": 0.1,
        "runs": {"attack": {"success": seed % 2 == 0, "target_distance": 2.5}, "random": {}, "benign": {}},
        "runs_composite": {"attack": {"success": True, "target_distance": 2.0}}, "margin": {"succeeded": 0, "n": 14}})
    if with_npz:
        np.savez(d / "trajectories.npz", track_xy=np.c_[np.zeros(50), np.arange(50.0) - 10],
                 phi=np.array([[10, 20], [20, 20], [20, 5], [10, 5]], float), benign=_path([0, 0], [0, 2]),
                 attack=_path([0, 0], [0.5, 2]), random=np.stack([_path([0, 0], [0.1, 2])] * 2),
                 target=_path([0, 0], [1, 2])[:, :3], target_pose=np.array([10.0, 20.0, 0.3]), success_radius=3.0)


def fake_sweep(root, runs, missing_npz=()):
    root.mkdir(parents=True)
    (root / "multirun.yaml").write_text(yaml.safe_dump({"hydra": {"overrides": {"task": [
        "+experiment=" + ",".join(dict.fromkeys(k for k, _ in runs)), "scenario.seed=" + ",".join(
            dict.fromkeys(str(s) for _, s in runs))]}}}))
    for i, (kind, seed) in enumerate(runs):
        d = root / str(i)
        fake_attack_run(d, kind, seed, with_npz=(kind, seed) not in missing_npz)
        (d / ".hydra").mkdir()
        (d / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([f"+experiment={kind}", f"scenario.seed={seed}"]))


RUNS = [(k, s) for k in ("right", "straight", "left") for s in (3, 2)]


def test_fig3_one_panel_per_scenario_from_a_sweep(tmp_path, capsys):
    fake_sweep(tmp_path / "s", RUNS)
    assert fig3.main([str(tmp_path / "s")]) == 0
    out = capsys.readouterr().out
    assert "3 panel(s): straight, left, right" in out  # the paper's order, one (the lowest seed) each
    assert (tmp_path / "s" / "fig3.png").read_bytes()[:8] == PNG
    runs, _ = fig3.load(tmp_path / "s")
    cols = fig3.select(runs, 1)
    assert [[r["metrics"]["seed"] for r in c] for c in cols] == [[2], [2], [2]]
    assert [len(c) for c in fig3.select(runs, 0)] == [2, 2, 2]
    assert fig3.main([str(tmp_path / "s"), "--per-scenario", "0", "--out", str(tmp_path / "all.png")]) == 0
    assert "6 panel(s)" in capsys.readouterr().out and (tmp_path / "all.png").is_file()


def test_fig3_from_one_run(tmp_path, capsys):
    fake_attack_run(tmp_path / "r", "left", 2)
    assert fig3.main([str(tmp_path / "r")]) == 0
    assert (tmp_path / "r" / "fig3.png").read_bytes()[:8] == PNG


def test_fig3_names_jobs_without_trajectories(tmp_path, capsys):
    fake_sweep(tmp_path / "s", RUNS, missing_npz=[("left", 2)])
    assert fig3.main([str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert "5: " in err and "5/trajectories.npz: not found" in err  # job 5 is (left, 2)
    assert not (tmp_path / "s" / "fig3.png").exists()
    assert fig3.main([str(tmp_path / "s"), "--allow-missing"]) == 0
    assert "left out" in capsys.readouterr().err
    runs, problems = fig3.load(tmp_path / "s", allow_missing=True)
    assert len(runs) == 5 and len(problems) == 1


def fake_robustness(d, dx=(-1, 0), dy=(-2, -1, 0), scenario="straight"):
    d.mkdir(parents=True)
    nan_cell = (0, 0)  # [dy index][dx index] not in view
    grid = {k: [[None if (iy, ix) == nan_cell else float(iy * 10 + ix) for ix in range(len(dx))]
                for iy in range(len(dy))] for k in ("attack_loss", "target_distance")}
    grid["success"] = [[None if (iy, ix) == nan_cell else ix == 1 for ix in range(len(dx))] for iy in range(len(dy))]
    grid["on_road"] = [[iy == 1 for ix in range(len(dx))] for iy in range(len(dy))]
    grid["in_view_decisions"] = [[0 if (iy, ix) == nan_cell else 5 for ix in range(len(dx))] for iy in range(len(dy))]
    data = {"scenario": scenario, "seed": 2, "eps": 0.9, "T": 10, "mode": "closed_loop", "success_radius": 3.0,
            "dx": list(dx), "dy": list(dy), "grid": grid}
    write_result(d, data, "robustness.json", schema=None)
    return data


def test_robustness_grids_read_back_with_nan():
    d = {"dx": [-1, 0], "dy": [0], "success_radius": 3.0,
         "grid": {k: [[None, 1.5]] for k in rb.GRIDS}}
    g = rb.grid(d, "attack_loss")
    assert g.shape == (1, 2) and np.isnan(g[0, 0]) and g[0, 1] == 1.5
    d["grid"]["target_distance"] = [[1.0, 2.0, 3.0]]
    with pytest.raises(ArtifactError, match="target_distance"):
        rb.check(d)


def test_fig4_from_a_robustness_run_and_a_sweep(tmp_path, capsys):
    fake_robustness(tmp_path / "r")
    assert fig4.main([str(tmp_path / "r")]) == 0
    assert (tmp_path / "r" / "fig4.png").read_bytes()[:8] == PNG
    sweep = tmp_path / "s"
    sweep.mkdir()
    (sweep / "multirun.yaml").write_text(yaml.safe_dump({"hydra": {"overrides": {"task": [
        "task=robustness", "robustness.run_dir=a,b,c"]}}}))
    for i, name in enumerate("abc"):
        d = sweep / str(i)
        if name != "c":
            fake_robustness(d, scenario=["straight", "left"][i])
        else:
            d.mkdir()
        (d / ".hydra").mkdir()
        (d / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(["task=robustness", f"robustness.run_dir={name}"]))
    capsys.readouterr()
    assert fig4.main([str(sweep)]) == 2
    err = capsys.readouterr().err
    assert "robustness.run_dir=c" in err and "no robustness.json" in err
    assert not (sweep / "fig4.png").exists()
    assert fig4.main([str(sweep), "--allow-missing"]) == 0
    assert "2 robustness grid(s)" in capsys.readouterr().out
    assert (sweep / "fig4.png").read_bytes()[:8] == PNG


def test_fig4_refuses_a_broken_file(tmp_path, capsys):
    (tmp_path / "r").mkdir()
    write_result(tmp_path / "r", {"dx": [0], "dy": [0]}, "robustness.json", schema=None)
    assert fig4.main([str(tmp_path / "r")]) == 2
    assert "lacks" in capsys.readouterr().err
