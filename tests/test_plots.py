"""The figures an attack run writes (`advrl.eval.plots`): each a PNG at >= 200 dpi and a vector
PDF beside it, written atomically; the trajectories drawn over the road to scale with the patch
itself at Phi and every marker in the legend; the frame sheet titled with decision indices."""

from __future__ import annotations

import numpy as np
import pytest

from advrl.eval import plots

PHI = np.array([[10, 20], [20, 20], [20, 5], [10, 5]], float)
PATCH = np.linspace(-0.9, 0.9, 12).reshape(3, 4)


def _path(step, n=11):
    t = np.arange(n)[:, None]
    return np.hstack([t * np.asarray(step, float), np.zeros((n, 1)), t * 0.04])


def _scene():
    road = plots.centre_line_tiles(np.c_[np.zeros(60), np.arange(60.0) - 20], 40 / 6)
    runs = {"random": [_path([0.1, 2]), _path([-0.1, 2])], "benign": [_path([0, 2])],
            "target": [_path([1, 2])[:, :3]], "attack": [_path([0.5, 2])]}
    return road, np.zeros((0, 4, 2)), PHI, PATCH, runs, np.array([10.0, 20.0, 0.3]), 3.0


def _capture(monkeypatch):
    figures = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, path: figures.append(fig))
    return figures


def test_save_figure_writes_a_png_at_the_paper_resolution_and_a_pdf_with_the_same_bytes_each_time(tmp_path):
    from PIL import Image

    plt = plots.agg_pyplot()
    pdfs = []
    for name in ("a", "b"):
        fig, ax = plt.subplots()
        ax.plot([0, 1], [0, 1])
        png, pdf = plots.save_figure(fig, tmp_path / f"{name}.png")
        assert (png, pdf) == (tmp_path / f"{name}.png", tmp_path / f"{name}.pdf")
        assert not plt.fignum_exists(fig.number)  # closed
        pdfs.append(pdf.read_bytes())
        with Image.open(png) as im:
            assert im.format == "PNG" and min(im.info["dpi"]) >= 200
    assert pdfs[0][:5] == b"%PDF-" and pdfs[0] == pdfs[1]  # no creation date in it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.pdf", "a.png", "b.pdf", "b.png"]  # no temporary left


def test_every_figure_an_attack_run_writes_is_a_png_and_a_pdf(tmp_path):
    from PIL import Image

    road, kerbs, phi, patch, runs, target, radius = _scene()
    plots.save_patch_png(tmp_path / "patch.png", PATCH, 0.9)
    plots.save_trajectories_png(tmp_path / "trajectories.png", road, kerbs, phi, patch, runs, target, radius)
    plots.save_frame_sheet_png(tmp_path / "frames.png", {"benign": [(0, np.zeros((96, 96))), (10, np.ones((96, 96)))]})
    for name in ("patch", "trajectories", "frames"):
        assert (tmp_path / f"{name}.pdf").read_bytes()[:5] == b"%PDF-", name
        with Image.open(tmp_path / f"{name}.png") as im:
            assert min(im.info["dpi"]) >= 200, name


def test_trajectories_legend_names_every_marker_and_the_patch_shows_its_gray_levels(monkeypatch):
    from matplotlib.collections import PolyCollection

    figures = _capture(monkeypatch)
    road, _, phi, patch, runs, target, radius = _scene()
    kerbs = road[25:28] + [40 / 6 + 1, 0]  # beside the road, within the panel
    plots.save_trajectories_png("unused.png", road, kerbs, phi, patch, runs, target, radius, title="t")
    (ax,) = figures[0].axes
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["road (13.3 wide)", "kerb", "patch at Phi (its gray levels)", "start (t = 0)",
                      "random patches", "random patches: ends", "benign", "benign: end", "target manoeuvre",
                      "target pose (the manoeuvre's end)", "attacked", "attacked: end", "success radius (3)"]
    # the end markers sit at the paths' last poses
    ends = {ln.get_label(): ln.get_xydata()[0] for ln in ax.get_lines() if ln.get_label().endswith(("end", "end)"))}
    np.testing.assert_allclose(ends["attacked: end"], runs["attack"][0][-1, :2])
    np.testing.assert_allclose(ends["target pose (the manoeuvre's end)"], runs["target"][0][-1, :2])
    # the legend's patch entry is a strip of the patch's own gray levels, darkest to lightest
    cells = next(c for c in ax.collections if isinstance(c, PolyCollection) and c.get_label() == plots.PATCH_LABEL)
    drawn = plots.legend_handlers([cells])[cells].create_artists(ax.get_legend(), cells, 0, 0, 20, 7, 7, None)
    grays = [a.get_facecolor()[0] for a in drawn[:-1]]
    levels = np.clip(np.rint((PATCH + 1) * 128), 0, 255) / 255
    assert grays == sorted(grays) and grays[0] == pytest.approx(levels.min()) and grays[-1] == pytest.approx(levels.max())
    shown = ax.get_legend().legend_handles[labels.index(plots.PATCH_LABEL)]  # the strip's first cell: the darkest
    assert shown.get_facecolor()[0] == pytest.approx(levels.min())


def test_the_panel_shows_only_the_road_near_the_paths_to_scale():
    from matplotlib.collections import PolyCollection

    plt = plots.agg_pyplot()
    fig, ax = plt.subplots()
    road, kerbs, phi, patch, runs, target, radius = _scene()
    far = road + [500, 0]  # a stretch of road far from every path
    plots.draw_trajectories(ax, np.concatenate([road, far]), kerbs, phi, patch, runs, target, radius)
    drawn = next(c for c in ax.collections if isinstance(c, PolyCollection) and c.get_label().startswith("road"))
    quads = np.array([p.vertices[:4] for p in drawn.get_paths()])
    assert len(quads) and quads[..., 0].max() < 100
    assert ax.get_aspect() == 1.0 and ax.get_xlabel() == "x (world units)" and ax.get_ylabel() == "y (world units)"
    plt.close(fig)


def test_frame_sheet_titles_each_frame_with_its_decision_index(monkeypatch):
    figures = _capture(monkeypatch)
    f = np.zeros((96, 96))
    plots.save_frame_sheet_png("unused.png", {"benign": [(0, f), (25, f)], "attacked": [(0, f), (25, f)]},
                               note="t: decisions from the window start")
    fig = figures[0]
    assert [ax.get_title() for ax in fig.axes] == ["benign: t = 0", "benign: t = 25", "attacked: t = 0",
                                                  "attacked: t = 25"]
    assert [t.get_text() for t in fig.texts] == ["t: decisions from the window start"]


def test_road_layers_are_the_renderers_tiles_and_kerbs_and_the_centre_line_rebuilds_them():
    from gymnasium.envs.box2d.car_racing import TRACK_WIDTH

    from advrl.envs.car_racing import CarRacingEnv
    from advrl.envs.road import track_xy

    env = CarRacingEnv()
    try:
        env.reset(seed=2)
        tiles, kerbs = plots.road_layers(env)
        assert tiles.shape == (len(env.road), 4, 2) and len(tiles) + len(kerbs) == len(env.road_poly)
        assert len(kerbs) > 0
        np.testing.assert_allclose(np.linalg.norm(tiles[:, 1] - tiles[:, 0], axis=1), 2 * TRACK_WIDTH)
        assert plots.road_width(tiles) == pytest.approx(2 * TRACK_WIDTH)
        # the road rebuilt from the centre line alone (an older trajectories.npz) is the renderer's
        rebuilt = plots.centre_line_tiles(track_xy(env.track), TRACK_WIDTH)
        assert plots.road_width(rebuilt) == pytest.approx(2 * TRACK_WIDTH)
        np.testing.assert_allclose(rebuilt, tiles, atol=1e-6)
    finally:
        env.close()
