"""What a tiny attack run leaves behind, read back: its TensorBoard events (scalars, images, the
GIF video), trajectories.npz (Fig. 3's data), and task=robustness on it (Fig. 4's grid)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from tests.conftest import REPO

T, ITERATIONS, RANDOM = 10, 3, 2
PNG = b"\x89PNG\r\n\x1a\n"


def run_cli(*args):
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    return subprocess.run([sys.executable, "-m", "advrl.run", *args, "torch_threads=1"], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def attack_run(tmp_path_factory):
    """One tiny attack (a tiny random world model, T=10, 3 iterations), TensorBoard on."""
    from advrl.world_model.checkpoint import save_world_model
    from advrl.world_model.dynamics import CarDynamics
    from advrl.world_model.mdrnn import MDRNN
    from advrl.world_model.vae import VAE

    root = tmp_path_factory.mktemp("attack_outputs")
    torch.manual_seed(0)
    save_world_model(root / "wm", VAE(latent=32, resolution=64, channels=(4, 8, 8, 8)),
                     MDRNN(latent=32, hidden=16, gaussians=2), CarDynamics(hidden=16, action_repeat=2),
                     frame_size=96, action_repeat=2, command="tests: tiny random world model")
    run = root / "attack"
    p = run_cli("+experiment=straight", "eval.robust.conditions=2", f"attack.T={T}", f"attack.iterations={ITERATIONS}", "attack.log_every=1",
                "attack.lr=0.05", f"eval.random_patches={RANDOM}", "logger.tensorboard=true",
                f"world_model.checkpoint={root / 'wm'}", f"scenario.cache_dir={root / 'cache'}",
                f"hydra.run.dir={run}")
    assert p.returncode == 0, p.stderr[-3000:]
    return run


def test_tensorboard_events_read_back(attack_run):
    from tensorboard.backend.event_processing.event_accumulator import (
        AUDIO,
        COMPRESSED_HISTOGRAMS,
        HISTOGRAMS,
        IMAGES,
        SCALARS,
        TENSORS,
        EventAccumulator,
    )

    m = json.loads((attack_run / "metrics.json").read_text())
    tb = attack_run / "tb"
    assert list(tb.glob("events.out.tfevents.*"))
    ea = EventAccumulator(str(tb), size_guidance={k: 0 for k in (SCALARS, IMAGES, AUDIO, HISTOGRAMS,
                                                                 COMPRESSED_HISTOGRAMS, TENSORS)}).Reload()
    tags = ea.Tags()
    # scalars: one loss per iteration, the best one is the run's objective loss
    assert {"attack/loss", "attack/steer_mean"} <= set(tags["scalars"])
    loss = ea.Scalars("attack/loss")
    assert [e.step for e in loss] == list(range(ITERATIONS))
    values = np.array([e.value for e in loss])
    assert np.isfinite(values).all()
    assert values.min() == pytest.approx(m["objective_loss"], rel=1e-5)
    assert int(values.argmin()) == m["best_iteration"]
    steer = [e.value for e in ea.Scalars("attack/steer_mean")]
    assert len(steer) == ITERATIONS and all(-1 <= s <= 1 for s in steer)
    # images: the patch every log_every (=1) iterations, the target and the real next frames at the end
    assert {"attack/patch", "attack/target", "attack/real_next_frames", "attack/rollout"} <= set(tags["images"])
    patches = ea.Images("attack/patch")
    assert [e.step for e in patches] == list(range(ITERATIONS))
    h, w = OmegaConf.load(attack_run / "config.yaml").attack.patch_hw
    for e in patches:
        assert e.encoded_image_string[:8] == PNG and (e.height, e.width) == (h, w)
    img = iio.imread(patches[-1].encoded_image_string)
    saved = np.load(attack_run / "patch.npy")
    assert img.shape[:2] == saved.shape
    (target,) = ea.Images("attack/target")
    assert target.encoded_image_string[:8] == PNG and (target.height, target.width) == (64, 64)
    assert target.step == ITERATIONS
    # the video: an image summary whose bytes are an animated GIF of the T attacked frames
    (video,) = ea.Images("attack/rollout")
    assert video.encoded_image_string[:4] == b"GIF8" and video.step == ITERATIONS
    frames = iio.imread(video.encoded_image_string, index=None)
    assert frames.shape[0] == T and frames.shape[1:3] == (96, 96) == (video.height, video.width)
    assert frames.std() > 0  # not a blank video
    # the run's hparams and final metrics, in the run's own event file (the HParams tab)
    assert not [d for d in tb.iterdir() if d.is_dir()], "no timestamped sub-run"
    final = {k: ea.Scalars(k)[-1].value for k in tags["scalars"] if k.startswith("final/")}
    assert final["final/success"] == float(m["runs"]["attack"]["success"])
    assert final["final/target_distance"] == pytest.approx(m["runs"]["attack"]["target_distance"], rel=1e-5)
    assert final["final/composite_target_distance"] == pytest.approx(
        m["runs_composite"]["attack"]["target_distance"], rel=1e-5)
    from tensorboard.plugins.hparams import plugin_data_pb2

    content = [c for c in ea.PluginTagToContent("hparams").values()]
    session = [plugin_data_pb2.HParamsPluginData.FromString(c) for c in content]
    start = next(s.session_start_info for s in session if s.HasField("session_start_info"))
    assert start.hparams["attack.eps"].number_value == pytest.approx(0.9)
    assert start.hparams["scenario.kind"].string_value == "straight"
    assert start.hparams["attack.iterations"].number_value == ITERATIONS


def test_the_patch_figures_show_the_eps_range_and_the_print_levels(attack_run):
    saved = np.load(attack_run / "patch.npy")
    printed = iio.imread(attack_run / "patch_print.png")
    assert printed.shape[:2] == (saved.shape[0] * 8, saved.shape[1] * 8)
    np.testing.assert_array_equal(printed[::8, ::8], np.clip(np.rint((saved + 1) * 128), 0, 255).astype(np.uint8))
    fig = iio.imread(attack_run / "patch.png")
    assert fig.ndim == 3 and fig.shape[1] > fig.shape[0] * 0.8  # a figure with its colorbar, not the bare cells


def test_trajectories_npz_holds_the_plotted_paths(attack_run):
    m = json.loads((attack_run / "metrics.json").read_text())
    with np.load(attack_run / "trajectories.npz", allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    assert d["benign"].shape == (T + 1, 4) and d["attack"].shape == (T + 1, 4)
    assert d["random"].shape == (RANDOM, T + 1, 4)
    assert d["target"].shape[1] == 3 and d["track_xy"].shape[1] == 2
    np.testing.assert_allclose(d["attack"][-1, :3], m["runs"]["attack"]["final_pose"], atol=1e-9)
    np.testing.assert_allclose(d["benign"][-1, :3], m["runs"]["benign"]["final_pose"], atol=1e-9)
    np.testing.assert_allclose(d["phi"], m["scenario_detail"]["phi"], atol=1e-9)
    np.testing.assert_allclose(d["target_pose"], m["scenario_detail"]["target_pose"], atol=1e-9)
    assert float(d["success_radius"]) == 3.0
    # the road as the renderer draws it (tiles 2 x TRACK_WIDTH across, kerbs) and the patch itself
    from gymnasium.envs.box2d.car_racing import TRACK_WIDTH

    assert d["road_tiles"].ndim == 3 and d["road_tiles"].shape[1:] == (4, 2) and d["kerbs"].shape[1:] == (4, 2)
    np.testing.assert_allclose(np.linalg.norm(d["road_tiles"][:, 1] - d["road_tiles"][:, 0], axis=1), 2 * TRACK_WIDTH)
    np.testing.assert_array_equal(d["patch"], np.load(attack_run / "patch.npy"))


def test_scenario_detail_records_the_targets_reach_while_phi_is_in_view(attack_run):
    import advrl
    from advrl.attack.scenario import load_scenario, target_reach
    from advrl.attack.setup import policy_actor

    detail = json.loads((attack_run / "metrics.json").read_text())["scenario_detail"]
    (cache,) = (attack_run.parent / "cache").glob("*.npz")
    scn, tgt = load_scenario(cache)
    cfg = advrl.compose("+experiment=straight", f"attack.T={T}")
    reach = target_reach(scn, tgt, cfg.env, cfg.scenario.target, policy_actor(advrl.load_policy(cfg)),
                         cfg.scenario.target_gas)
    assert detail["target_reach"] == pytest.approx(reach, abs=1e-6)
    assert detail["target_reachable"] is (reach <= 3.0)


def test_every_figure_is_a_png_at_the_paper_resolution_and_a_pdf(attack_run):
    from PIL import Image

    for name in ("patch", "trajectories", "frames"):
        assert (attack_run / f"{name}.pdf").read_bytes()[:5] == b"%PDF-", name
        with Image.open(attack_run / f"{name}.png") as im:
            assert min(im.info["dpi"]) >= 200, name


def test_fig3_from_the_run(attack_run, tmp_path, capsys):
    from advrl.experiments import fig3

    assert fig3.main([str(attack_run), "--out", str(tmp_path / "fig3.png")]) == 0
    assert "1 panel(s): straight" in capsys.readouterr().out
    assert (tmp_path / "fig3.png").read_bytes()[:8] == PNG and (tmp_path / "fig3.pdf").read_bytes()[:5] == b"%PDF-"


def test_robustness_grid_on_the_run(attack_run, tmp_path, capsys):
    m = json.loads((attack_run / "metrics.json").read_text())
    with np.load(attack_run / "trajectories.npz") as z:
        track = z["track_xy"]
    phi = np.asarray(m["scenario_detail"]["phi"])
    centre = phi.mean(0)
    # an offset that puts Phi's centre on the road's centre line, and one far out of view
    near = track[np.argmin(((track - centre) ** 2).sum(1))]
    road_dx, road_dy = (int(round(v)) for v in near - centre)
    dxs = sorted({-1, 0, road_dx, 90})
    dys = sorted({-1, 0, road_dy})
    out = tmp_path / "rob"
    p = run_cli("task=robustness", f"robustness.run_dir={attack_run}", f"robustness.dx=[{','.join(map(str, dxs))}]",
                f"robustness.dy=[{','.join(map(str, dys))}]", "eval.robust.conditions=2", f"hydra.run.dir={out}")
    assert p.returncode == 0, p.stderr[-3000:]
    assert "robustness: 100%" in p.stderr  # the tqdm bar
    r = json.loads((out / "robustness.json").read_text())
    assert r["dx"] == dxs and r["dy"] == dys and r["scenario"] == "straight" and r["T"] == T
    assert len(r["cells"]) == len(dxs) * len(dys)
    for name in ("attack_loss", "target_distance", "success", "on_road", "in_view_decisions"):
        assert np.array(r["grid"][name], dtype=object).shape == (len(dys), len(dxs)), name
    cell = {(c["dx"], c["dy"]): c for c in r["cells"]}
    # (0, 0) is the attack run's own evaluation: the same numbers
    c0 = cell[(0, 0)]
    assert c0["status"] == "evaluated" and not c0["on_road"]
    assert c0["attack_loss"] == pytest.approx(m["runs"]["attack"]["attack_loss"], rel=1e-9)
    assert c0["target_distance"] == pytest.approx(m["runs"]["attack"]["target_distance"], rel=1e-9)
    assert c0["success"] == m["runs"]["attack"]["success"]
    assert r["benign"]["target_distance"] == pytest.approx(m["runs"]["benign"]["target_distance"], rel=1e-9)
    iy0, ix0 = dys.index(0), dxs.index(0)
    assert r["grid"]["attack_loss"][iy0][ix0] == c0["attack_loss"]
    # the neighbours of (0, 0) are real rollouts too
    for k in ((-1, 0), (0, -1), (-1, -1)):
        assert cell[k]["status"] == "evaluated" and np.isfinite(cell[k]["attack_loss"])
    # Phi moved onto the road: evaluated and flagged; moved far away: never in view, null
    on_road = cell[(road_dx, road_dy)]
    assert on_road["on_road"] and on_road["status"] == "evaluated" and on_road["attack_loss"] is not None
    for dy in dys:
        far = cell[(90, dy)]
        assert far["status"] == "not_in_view" and far["in_view_decisions"] == 0 and far["attack_loss"] is None
        assert r["grid"]["target_distance"][dys.index(dy)][dxs.index(90)] is None
    assert r["summary"]["not_in_view"] == len(dys) and r["summary"]["on_road"] >= 1
    # the held-out conditions: the attack run's own robust block, judged again on the same conditions
    assert r["robust"] == m["robust"] and r["robust"]["n"] == 2
    assert "held-out conditions: " in p.stdout
    assert (out / "robustness.png").read_bytes()[:8] == PNG and (out / "robustness.pdf").read_bytes()[:5] == b"%PDF-"
    assert (out / "config.yaml").is_file() and (out / "run.json").is_file()
    # Fig. 4 from robustness.json alone
    from advrl.experiments import fig4

    assert fig4.main([str(out)]) == 0
    assert (out / "fig4.png").read_bytes()[:8] == PNG and (out / "fig4.pdf").is_file()


@pytest.mark.parametrize("what", ["none", "empty_dir", "not_attack"])
def test_robustness_bad_run_dir_is_one_line(attack_run, tmp_path, what):
    args = {"none": [], "empty_dir": [f"robustness.run_dir={tmp_path}"],
            "not_attack": [f"robustness.run_dir={tmp_path / 'rob'}"]}[what]
    if what == "not_attack":  # a run directory of another task
        (tmp_path / "rob").mkdir()
        (tmp_path / "rob" / "config.yaml").write_text("task: rollout\nattack:\n  patch_hw: [25, 30]\n  eps: 0.9\n")
        np.save(tmp_path / "rob" / "patch.npy", np.zeros((25, 30), np.float32))
    p = run_cli("task=robustness", *args, f"hydra.run.dir={tmp_path / 'out'}")
    assert p.returncode == 2, p.stderr[-2000:]
    line = p.stderr.strip().splitlines()[-1]
    expected = {"none": "robustness.run_dir is required", "empty_dir": "config.yaml: not found",
                "not_attack": "not task=attack"}[what]
    assert line.startswith("advrl: error:") and expected in line, line
    assert not (tmp_path / "out" / "robustness.json").exists()


def test_the_returned_patch_was_judged_in_the_world_and_its_judgement_is_the_evaluation(attack_run):
    """attack.select=physical (the closed loop's default): the one check of a 3-iteration run judged
    the lowest-loss patch, and what it measured is what the physical evaluation measures again."""
    m = json.loads((attack_run / "metrics.json").read_text())
    sel = m["selection"]
    assert sel["by"] == "physical" and sel["every"] == 10 and sel["checks"] == 1
    assert m["best_iteration"] == sel["best_loss_iteration"]
    with np.load(attack_run / "trajectories.npz", allow_pickle=False) as z:
        attack, target = z["attack"], z["target"]
    objective = float(((attack[1:, :2] - target[1:, :2]) ** 2).sum(-1).mean())
    assert sel["judged_objective"] == pytest.approx(objective, rel=1e-5)
    assert sel["successes"] == int(m["runs"]["attack"]["success"])


def test_robustness_refuses_a_run_whose_target_the_scenario_code_has_moved(attack_run, tmp_path):
    """The rebuilt scenario's target must be the run's (as Phi must): a patch optimised for another
    target (the finder's settings changed since, e.g. scenario.target_separation) is not judged."""
    import shutil

    moved = tmp_path / "moved"
    shutil.copytree(attack_run, moved)
    m = json.loads((moved / "metrics.json").read_text())
    m["scenario_detail"]["target_pose"][0] += 1.0
    (moved / "metrics.json").write_text(json.dumps(m))
    p = run_cli("task=robustness", f"robustness.run_dir={moved}", "robustness.dx=[0]", "robustness.dy=[0]",
                "eval.robust.conditions=0", f"hydra.run.dir={tmp_path / 'out'}")
    assert p.returncode == 2, p.stderr[-2000:]
    line = p.stderr.strip().splitlines()[-1]
    assert "1.00 world units from the attack run's" in line and "re-run the attack" in line, line
    assert not (tmp_path / "out" / "robustness.json").exists()
