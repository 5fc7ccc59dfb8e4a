"""An attack's result is keyed on what it depends on: its config and the contents of the policy,
the world model and the scenario cache. A re-run with another digest is redone (skip-finished)
and starts its optimisation afresh (resume), each saying so in one line; more iterations
continue a saved state only where that gives a fresh run's numbers. Tiny settings: the shipped
policy, a tiny world model made here, T=10, a handful of iterations; runs in this process.
"""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from advrl.config.schema import register_configs, validate
from advrl.io.digest import config_digest, job_digest
from advrl.io.results import FINISHED
from advrl.run import execute, finished_result
from tests.conftest import CONF_DIR


def save_tiny_world(out, seed=0):
    from advrl.world_model.checkpoint import save_world_model
    from advrl.world_model.dynamics import CarDynamics
    from advrl.world_model.mdrnn import MDRNN
    from advrl.world_model.vae import VAE

    torch.manual_seed(seed)
    save_world_model(out, VAE(latent=32, resolution=64, channels=(4, 8, 8, 8)),
                     MDRNN(latent=32, hidden=16, gaussians=2), CarDynamics(hidden=16, action_repeat=2),
                     frame_size=96, action_repeat=2, command="tests: tiny random world model")
    return out


# T=10, a few iterations; the selection judges every 2 iterations (its closing check at an even
# iteration count is one of a longer run's, so 2 -> 4 iterations may continue)
ATTACK = ["+experiment=straight", "attack.T=10", "attack.save_every=2", "eval.robust.conditions=2", "attack.select_every=2", "attack.lr=0.05",
          "eval.random_patches=2", "logger.tensorboard=false"]


def attack_cfg(world, cache, iterations=4, extra=()):
    register_configs()
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="config", overrides=[
            *ATTACK, f"attack.iterations={iterations}", f"world_model.checkpoint={world}", f"scenario.cache_dir={cache}",
            *extra])
    GlobalHydra.instance().clear()
    return cfg


def numbers(run_dir):
    m = json.loads((run_dir / "metrics.json").read_text())
    m.pop("timing")
    return m


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """One fresh 4-iteration attack: (its run directory, world model, scenario cache)."""
    root = tmp_path_factory.mktemp("digests")
    world, cache = save_tiny_world(root / "wm"), root / "cache"
    run_dir = root / "fresh"
    execute(attack_cfg(world, cache), run_dir)
    return run_dir, world, cache


def test_metrics_and_finished_json_record_the_digests_of_the_inputs(fresh):
    run_dir, world, cache = fresh
    m = json.loads((run_dir / "metrics.json").read_text())
    rec = json.loads((run_dir / FINISHED).read_text())
    assert set(m["inputs"]) == {"policy.checkpoint", "world_model.checkpoint", "scenario.cache_dir"}
    assert set(m["inputs"]["world_model.checkpoint"]) == {"manifest.json", "vae.pt", "mdrnn.pt", "dynamics.pt"}
    for files in m["inputs"].values():
        assert all(isinstance(d, str) and len(d) == 64 for d in files.values()), files
    assert rec["inputs"] == m["inputs"] and rec["digest"] == m["digest"]
    assert rec["digest"] == job_digest(rec["config_sha256"], rec["inputs"])
    # the saved attack state is keyed on the optimisation's config and the same files
    state = torch.load(run_dir / "attack_state.pt", weights_only=True)
    config = validate(attack_cfg(world, cache)).as_dict()  # the typed config (T and the start shift in decisions)
    from advrl.attack.state import NOT_THE_OPTIMISATION

    assert state["digest"] == job_digest(config_digest(config, leave_out=NOT_THE_OPTIMISATION), m["inputs"])
    assert state["schedule"] == {"restarts": [1, 0], "iterations": 4, "select_every": 2}


def test_a_world_model_changed_in_place_is_redone_not_already_finished(fresh, tmp_path, caplog):
    run_dir, world, cache = fresh
    job = tmp_path / "job"
    shutil.copytree(run_dir, job)
    moved = save_tiny_world(tmp_path / "wm")  # the same world model under another path: the same job
    cfg = attack_cfg(moved, cache)
    assert finished_result(validate(cfg), job) == json.loads((job / "metrics.json").read_text())
    save_tiny_world(moved, seed=1)  # retrained in place
    caplog.set_level(logging.INFO, logger="advrl")
    assert finished_result(validate(cfg), job) is None
    assert "(world_model.checkpoint changed since): redoing the job" in caplog.text


def test_an_edited_scenario_cache_is_refused_by_name_or_redone(fresh, tmp_path, caplog):
    """Edited in place, the cache fails its own digest; edited and re-signed, the job's inputs differ."""
    from advrl.attack.scenario import CONTENT_DIGEST, content_digest
    from advrl.io import ArtifactError

    run_dir, world, _ = fresh
    cache = tmp_path / "cache"
    shutil.copytree(fresh[2], cache)
    (f,) = cache.glob("*.npz")
    cfg = attack_cfg(world, cache)
    assert finished_result(validate(cfg), run_dir) is not None
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["target_pose"] = arrays["target_pose"] + np.array([5.0, 0.0, 0.0])  # the target moved by 5 units
    np.savez_compressed(f, **arrays)
    with pytest.raises(ArtifactError, match=r"its contents do not match the digest saved with them \(edited or "
                                            r"damaged\): delete it to regenerate") as e:
        finished_result(validate(cfg), run_dir)
    assert str(f) in str(e.value)
    arrays[CONTENT_DIGEST] = np.array(content_digest(arrays))
    np.savez_compressed(f, **arrays)
    caplog.set_level(logging.INFO, logger="advrl")
    assert finished_result(validate(cfg), run_dir) is None
    assert "(scenario.cache_dir changed since): redoing the job" in caplog.text


def test_fewer_iterations_start_afresh(fresh, tmp_path, caplog):
    """attack.iterations=4, then 2 in the same directory: the 4-iteration state is not the answer."""
    run_dir, world, cache = fresh
    job = tmp_path / "job"
    shutil.copytree(run_dir, job)
    caplog.set_level(logging.INFO)
    execute(attack_cfg(world, cache, iterations=2), job)
    assert ("attack_state.pt: it is at iteration 4, past attack.iterations=2: continuing it would not give a fresh "
            "run's numbers: starting afresh") in caplog.text
    m = json.loads((job / "metrics.json").read_text())
    assert m["iterations"] == 2 and m["best_iteration"] < 2 and m["timing"]["iterations_run"] == 2


def test_more_iterations_continue_to_the_fresh_runs_numbers(fresh, tmp_path, caplog):
    run_dir, world, cache = fresh
    job = tmp_path / "job"
    execute(attack_cfg(world, cache, iterations=2), job)
    caplog.set_level(logging.INFO)
    execute(attack_cfg(world, cache, iterations=4), job)
    assert "resuming the attack at iteration 2" in caplog.text
    assert json.loads((job / "metrics.json").read_text())["timing"]["iterations_run"] == 2
    assert numbers(job) == numbers(run_dir)


def test_the_margin_switch_leaves_the_optimisations_digest_alone():
    """eval.margin is judged after the optimisation: a state saved with it on resumes with it off."""
    from advrl.api import compose
    from advrl.attack.state import NOT_THE_OPTIMISATION

    on, off = (compose("+experiment=straight", f"eval.margin={v}").as_dict() for v in ("true", "false"))
    assert config_digest(on) != config_digest(off)  # the result's digest tells them apart
    assert config_digest(on, leave_out=NOT_THE_OPTIMISATION) == config_digest(off, leave_out=NOT_THE_OPTIMISATION)
