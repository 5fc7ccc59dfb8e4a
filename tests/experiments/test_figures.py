"""Fig. 3 and Fig. 4 are drawn from saved run outputs only (fabricated here): trajectories.npz +
metrics.json per attack job, robustness.json per robustness job; missing jobs are named."""

from __future__ import annotations

from pathlib import Path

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


TRACK = np.c_[np.zeros(50), np.arange(50.0) - 10]  # a straight road up the y axis
PHI = np.array([[10, 20], [20, 20], [20, 5], [10, 5]], float)
PATCH = np.linspace(-0.9, 0.9, 6).reshape(2, 3)  # (h, w) normalised gray


def fake_trajectories(**changes) -> dict:
    """The arrays of a trajectories.npz as task=attack writes it (a straight road of 2 x 6.67 width)."""
    half = 40 / 6
    y = TRACK[:, 1]
    tiles = np.stack([np.c_[-half + 0 * y, y], np.c_[half + 0 * y, y], np.c_[half + 0 * y, y + 1],
                      np.c_[-half + 0 * y, y + 1]], axis=1)
    arrays = {"track_xy": TRACK, "road_tiles": tiles, "kerbs": tiles[:2] + [half + 1, 0], "phi": PHI, "patch": PATCH,
              "benign": _path([0, 0], [0, 2]), "attack": _path([0, 0], [0.5, 2]),
              "random": np.stack([_path([0, 0], [0.1, 2])] * 2), "target": _path([0, 0], [1, 2])[:, :3],
              "target_pose": np.array([10.0, 20.0, 0.3]), "success_radius": np.float64(3.0)}
    return {**arrays, **changes}


def fake_attack_run(d, kind, seed, with_npz=True, **changes):
    """An attack job's metrics.json and trajectories.npz (`changes`: arrays replaced, None: left out,
    the patch then in patch.npy as a run made before the npz held it)."""
    d.mkdir(parents=True)
    write_result(d, {
        "scenario": kind, "seed": seed, "mode": "closed_loop", "eps": 0.9, "T": 10, "attack_loss": 0.1,
        "runs": {"attack": {"success": seed % 2 == 0, "target_distance": 2.5}, "random": {}, "benign": {}},
        "runs_composite": {"attack": {"success": True, "target_distance": 2.0}}, "margin": {"succeeded": 0, "n": 14}})
    if with_npz:
        arrays = {k: v for k, v in fake_trajectories(**changes).items() if v is not None}
        np.savez(d / "trajectories.npz", **arrays)
        if "patch" not in arrays:
            np.save(d / "patch.npy", PATCH)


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


def test_fig3_plots_every_job_of_a_sweep_a_column_per_scenario(tmp_path, capsys):
    fake_sweep(tmp_path / "s", RUNS)
    assert fig3.main([str(tmp_path / "s")]) == 0
    captured = capsys.readouterr()
    assert "6 panel(s): straight, left, right" in captured.out  # the paper's order, every job
    assert "left out" not in captured.err
    assert (tmp_path / "s" / "fig3.png").read_bytes()[:8] == PNG
    assert (tmp_path / "s" / "fig3.pdf").read_bytes()[:5] == b"%PDF-"
    runs, _ = fig3.load(tmp_path / "s")
    cols, left_out = fig3.select(runs)
    assert [[r["metrics"]["seed"] for r in c] for c in cols] == [[2, 3], [2, 3], [2, 3]] and left_out == []


def test_fig3_per_scenario_names_the_jobs_it_leaves_out(tmp_path, capsys):
    fake_sweep(tmp_path / "s", RUNS)
    assert fig3.main([str(tmp_path / "s"), "--per-scenario", "1", "--out", str(tmp_path / "one.png")]) == 0
    captured = capsys.readouterr()
    assert "3 panel(s): straight, left, right" in captured.out and (tmp_path / "one.pdf").is_file()
    left_out = [line for line in captured.err.splitlines() if "left out" in line]
    # RUNS: jobs 0..5 are (right 3), (right 2), (straight 3), (straight 2), (left 3), (left 2): the seeds 3 go
    assert sorted(left_out) == sorted(f"experiments: warning: left out: {job} ({kind} seed 3) (--per-scenario 1)"
                                      for job, kind in (("0", "right"), ("2", "straight"), ("4", "left")))


def test_fig3_refuses_more_rows_than_a_figure_holds_and_names_the_way_out(tmp_path, capsys, monkeypatch):
    fake_sweep(tmp_path / "s", RUNS)
    monkeypatch.setattr(fig3, "MAX_ROWS", 1)
    assert fig3.main([str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("experiments: error: ")
    assert "2 straight jobs, 2 left jobs, 2 right jobs: one figure holds 1 rows" in err[0] and "--per-scenario" in err[0]
    assert not (tmp_path / "s" / "fig3.png").exists()
    assert fig3.main([str(tmp_path / "s"), "--per-scenario", "1"]) == 0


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


def _captured_figure(monkeypatch, module):
    """Run `module`'s figure writer into a list instead of onto disk: the figures it drew."""
    figures = []

    def capture(fig, path):
        figures.append(fig)
        return Path(path), Path(path).with_suffix(".pdf")

    monkeypatch.setattr(module, "save_figure", capture)
    return figures


def test_fig3_panels_have_axis_labels_with_units_and_one_legend_with_the_end_markers(tmp_path, monkeypatch):
    fake_sweep(tmp_path / "s", RUNS)
    figures = _captured_figure(monkeypatch, fig3)
    assert fig3.main([str(tmp_path / "s")]) == 0
    (fig,) = figures
    panels = [ax for ax in fig.axes if ax.has_data()]
    assert len(panels) == 6
    for ax in panels:
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (world units)", "y (world units)")
        assert "world units from the target" in ax.get_title()
        assert ax.get_aspect() == 1.0  # to scale
    (legend,) = fig.legends
    labels = [t.get_text() for t in legend.get_texts()]
    assert {"road (13.3 wide)", "kerb", "patch at Phi (its gray levels)", "start (t = 0)", "benign: end",
            "random patches: ends", "attacked: end", "target pose (the manoeuvre's end)",
            "success radius (3)"} <= set(labels)
    assert len(labels) == len(set(labels))  # once each, not once a panel


@pytest.mark.parametrize("key, value, words", [
    ("attack", np.r_[_path([0, 0], [0.5, 2])[:5], np.full((1, 4), np.nan)], "attack holds 4 NaN or infinite value(s) of 24"),
    ("target_pose", np.array([np.inf, 1.0, 0.0]), "target_pose holds 1 NaN or infinite value(s) of 3"),
    ("road_tiles", np.full((3, 4, 2), np.nan), "road_tiles holds 24 NaN"),
    ("patch", np.array([[0.1, np.nan]]), "patch holds 1 NaN"),
    ("phi", np.zeros((3, 2)), "phi has shape (3, 2), expected (4, 2)"),
    ("benign", np.zeros((5,)), "benign has shape (5,), expected (n, >=2)"),
    ("success_radius", np.float64(-1.0), "success_radius is -1, expected > 0"),
], ids=["nan-path", "inf-pose", "nan-road", "nan-patch", "phi-shape", "path-shape", "negative-radius"])
def test_fig3_on_a_bad_array_is_one_line_naming_the_file_and_the_array(tmp_path, capsys, key, value, words):
    fake_attack_run(tmp_path / "r", "straight", 2, **{key: value})
    assert fig3.main([str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("experiments: error: "), err
    assert f"{tmp_path / 'r' / 'trajectories.npz'}: {words}" in lines[0]
    assert not (tmp_path / "r" / "fig3.png").exists()


def test_fig3_names_a_sweep_job_with_nan_and_plots_the_others_when_allowed(tmp_path, capsys):
    fake_sweep(tmp_path / "s", RUNS[:2])
    f = tmp_path / "s" / "1" / "trajectories.npz"
    np.savez(f, **fake_trajectories(benign=np.full((11, 4), np.nan)))
    assert fig3.main([str(tmp_path / "s")]) == 2
    assert f"1: {f}: benign holds 44 NaN" in capsys.readouterr().err
    assert fig3.main([str(tmp_path / "s"), "--allow-missing"]) == 0
    assert "1 panel(s)" in capsys.readouterr().out


def test_fig3_draws_the_road_to_scale_and_the_patch_cell_by_cell_at_phi(tmp_path, monkeypatch):
    from matplotlib.collections import PolyCollection

    from advrl.envs.ground_patch import cell_quads

    fake_attack_run(tmp_path / "r", "straight", 2)
    figures = _captured_figure(monkeypatch, fig3)
    assert fig3.main([str(tmp_path / "r")]) == 0
    (ax,) = [a for a in figures[0].axes if a.has_data()]
    by_label = {c.get_label(): c for c in ax.collections if isinstance(c, PolyCollection)}
    road = np.array([p.vertices[:4] for p in by_label["road (13.3 wide)"].get_paths()])
    assert len(road) and np.allclose(np.ptp(road[..., 0], axis=1), 2 * 40 / 6)  # the road's full width, to scale
    cells = by_label["patch at Phi (its gray levels)"]
    quads = np.array([p.vertices[:4] for p in cells.get_paths()])
    np.testing.assert_allclose(quads, cell_quads(PHI, *PATCH.shape))
    levels = np.clip(np.rint((PATCH + 1) * 128), 0, 255).ravel() / 255  # the renderer's gray levels, row-major
    np.testing.assert_allclose(cells.get_facecolor()[:, :3], np.repeat(levels[:, None], 3, axis=1))


def test_fig3_on_a_run_written_before_the_npz_held_road_tiles_and_patch(tmp_path, monkeypatch):
    from matplotlib.collections import PolyCollection

    fake_attack_run(tmp_path / "r", "straight", 2, road_tiles=None, kerbs=None, patch=None)
    figures = _captured_figure(monkeypatch, fig3)
    assert fig3.main([str(tmp_path / "r")]) == 0
    (ax,) = [a for a in figures[0].axes if a.has_data()]
    labels = {c.get_label(): c for c in ax.collections if isinstance(c, PolyCollection)}
    assert "road (13.3 wide)" in labels and "kerb" not in labels  # rebuilt from the centre line: 2 x TRACK_WIDTH
    assert len(labels["patch at Phi (its gray levels)"].get_paths()) == PATCH.size  # from patch.npy


@pytest.mark.parametrize("script, make", [(fig3, lambda d: fake_attack_run(d, "left", 2)), (fig4, fake_robustness)],
                         ids=["fig3", "fig4"])
def test_figure_scripts_refuse_an_out_that_is_not_a_png(tmp_path, capsys, script, make):
    make(tmp_path / "r")
    assert script.main([str(tmp_path / "r"), "--out", str(tmp_path / "fig.jpg")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0] and "fig.jpg" in err[0] and "must end in .png" in err[0]
    assert not list(tmp_path.glob("fig.*"))


def test_fig4_writes_a_pdf_and_a_png_at_the_paper_resolution(tmp_path, capsys):
    from PIL import Image

    fake_robustness(tmp_path / "r")
    assert fig4.main([str(tmp_path / "r"), "--out", str(tmp_path / "f4.png")]) == 0
    assert "f4.pdf" in capsys.readouterr().out
    assert (tmp_path / "f4.pdf").read_bytes()[:5] == b"%PDF-"
    with Image.open(tmp_path / "f4.png") as im:
        assert min(im.info["dpi"]) >= 200
