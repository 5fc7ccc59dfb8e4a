"""Bad files and faults that end in one line naming what is wrong, never a traceback: attack
states, world-model manifests, scenario caches, directories that cannot be written (checked
before the work that would be lost), a disk full in Hydra's own stage, Ctrl-C."""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch

from advrl.attack.scenario import (
    CONTENT_DIGEST,
    Scenario,
    Target,
    content_digest,
    get_scenario,
    load_scenario,
    save_scenario,
)
from advrl.config.schema import EnvConfig
from advrl.io import ArtifactError
from tests.conftest import REPO
from tests.reliability.helpers import ENV, run_cli, sigint_default
from tests.reliability.test_attack_digests import ATTACK, attack_cfg, numbers, save_tiny_world

TINY_ROLLOUT = ["task=rollout", "rollout.episodes=1", "rollout.max_decisions=3"]


def only_line(p: subprocess.CompletedProcess) -> str:
    """The run's one error line (it must be its last line on stderr, with no traceback)."""
    assert "Traceback" not in p.stderr, p.stderr[-3000:]
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("advrl:")]
    assert len(lines) == 1 and p.stderr.rstrip().splitlines()[-1] == lines[0], p.stderr[-3000:]
    return lines[0]


# --- the attack state ----------------------------------------------------------------------------
def _load(path):
    from advrl.attack.state import load_state

    return load_state(path, "digest", {"restarts": [1, 0], "iterations": 10, "select_every": None}, "cpu")


def test_an_empty_attack_state_is_one_line(tmp_path):
    (tmp_path / "attack_state.pt").write_bytes(b"")
    with pytest.raises(ArtifactError) as e:
        _load(tmp_path / "attack_state.pt")
    assert str(e.value).startswith(f"{tmp_path / 'attack_state.pt'}: unreadable attack state (")
    assert str(e.value).endswith("); delete it to start afresh") and "\n" not in str(e.value)


@pytest.mark.parametrize("payload, words", [
    ([1, 2, 3], "holds a list, not an attack state"),
    ({"iteration": 3}, "not an attack state (missing or malformed: patch, best_patch"),
    ({"iteration": "3", "patch": torch.zeros(1), "best_patch": torch.zeros(1), "best_loss": 1.0,
      "best_iteration": 0, "losses": torch.zeros(1), "backtracks": torch.zeros(0), "digest": "digest",
      "schedule": {}, "checks": torch.zeros(0, 3), "candidate": None, "chosen": None},
     "not an attack state (missing or malformed: iteration)"),
], ids=["list", "dict-lacking-keys", "wrong-type"])
def test_an_attack_state_that_is_not_one_is_refused_by_name(tmp_path, payload, words):
    torch.save(payload, tmp_path / "attack_state.pt")
    with pytest.raises(ArtifactError, match=re.escape(words)) as e:
        _load(tmp_path / "attack_state.pt")
    assert str(tmp_path / "attack_state.pt") in str(e.value)


# --- the world model -----------------------------------------------------------------------------
def test_a_world_model_without_g_is_refused_where_the_attack_needs_g(tmp_path, compose_cfg):
    from advrl.attack.setup import load_world
    from advrl.config.schema import ConfigError, validate
    from advrl.world_model.checkpoint import save_world_model
    from advrl.world_model.mdrnn import MDRNN
    from advrl.world_model.vae import VAE

    save_world_model(tmp_path, VAE(latent=32, resolution=64, channels=(4, 8, 8, 8)),
                     MDRNN(latent=32, hidden=16, gaussians=2), None, frame_size=96, action_repeat=2)
    with pytest.raises(ConfigError) as e:  # the default: objective=state, pose_gradient=true
        load_world(validate(compose_cfg(["+experiment=straight", f"world_model.checkpoint={tmp_path}"])), "cpu")
    assert str(e.value) == (f"{tmp_path}: the world model has no car dynamics g (dynamics.pt), which "
                            f"attack.objective=state, attack.pose_gradient=true need: use a world model trained "
                            f"with g, or attack.objective=frame attack.pose_gradient=false attack.mode=closed_loop")
    world = load_world(validate(compose_cfg(["+experiment=straight", f"world_model.checkpoint={tmp_path}",
                                             "attack.objective=frame", "attack.pose_gradient=false"])), "cpu")
    assert world.dynamics is None  # Eq. 5 in the closed loop needs no g


@pytest.mark.parametrize("damage, words", [
    (lambda e: e.pop("sha256"), "part 'vae' lacks 'sha256' (each part needs file, sha256, config); re-save the "
                                "world model"),
    (lambda e: e.pop("config"), "part 'vae' lacks 'config'"),
    (lambda e: e.update(file=3), "part 'vae' lacks 'file'"),
], ids=["sha256", "config", "file"])
def test_a_manifest_part_without_its_sha256_file_or_config_is_one_line(tmp_path, damage, words):
    from advrl.world_model.checkpoint import load_world_model

    save_tiny_world(tmp_path)
    m = json.loads((tmp_path / "manifest.json").read_text())
    damage(m["files"]["vae"])
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ArtifactError) as e:
        load_world_model(tmp_path)
    assert str(e.value).startswith(f"{tmp_path / 'manifest.json'}: {words}"), str(e.value)


# --- the scenario cache --------------------------------------------------------------------------
def tiny_scenario(T=3, start=2) -> tuple[Scenario, Target]:
    scn = Scenario(kind="straight", seed=2, T=T, start=start, start_actions=np.zeros((start, 3), np.float32),
                   phi=np.zeros((4, 2)), side=1, benign_poses=np.zeros((T + 1, 3)),
                   benign_actions=np.zeros((T, 3), np.float32), in_view=np.zeros(T + 1), heading_change=0.0)
    tgt = Target(frames=np.zeros((4, 96, 96), np.float32), pose=np.zeros(3), trajectory=np.zeros((T + 1, 3)),
                 steer=0.1, off_road_at=2)
    return scn, tgt


def _resave(path, **changes):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    arrays[CONTENT_DIGEST] = np.array(content_digest(arrays))  # signed as if the code had made it
    np.savez_compressed(path, **arrays)


def test_a_cache_array_of_the_wrong_shape_is_refused_by_name(tmp_path):
    path = tmp_path / "c.npz"
    save_scenario(path, *tiny_scenario())
    assert load_scenario(path, frame_stack=4)[0].T == 3
    _resave(path, scenario_phi=np.zeros((3, 2)))
    with pytest.raises(ArtifactError) as e:
        load_scenario(path, frame_stack=4)
    assert str(e.value) == (f"{path}: scenario cache array scenario_phi has shape (3, 2), expected (4, 2) (T=3, "
                            f"start=2): delete it to regenerate")


def test_an_edited_cache_is_refused_and_one_without_a_digest_is_recomputed(tmp_path):
    path = tmp_path / "c.npz"
    save_scenario(path, *tiny_scenario())
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez_compressed(path, **{**arrays, "target_pose": arrays["target_pose"] + 5})
    with pytest.raises(ArtifactError, match="its contents do not match the digest saved with them"):
        load_scenario(path)
    arrays.pop(CONTENT_DIGEST)  # saved by an older advrl
    np.savez_compressed(path, **arrays)
    assert load_scenario(path) is None  # get_scenario then recomputes it


def _finder_must_not_run(*a, **kw):
    raise AssertionError("the scenario finder ran before the cache directory was checked")


@pytest.mark.parametrize("where", ["a file", "under a file", "read-only"])
def test_a_cache_dir_that_cannot_be_written_is_refused_before_the_finders_work(tmp_path, monkeypatch, where):
    import advrl.attack.scenario as S
    import advrl.io.atomic as atomic

    monkeypatch.setattr(S, "find_scenario", _finder_must_not_run)
    cache = tmp_path / "cache"
    if where == "a file":
        cache.write_text("not a directory")
        words = f"scenario.cache_dir={str(cache)!r} names a file, not a directory"
    elif where == "under a file":
        (tmp_path / "f").write_text("")
        cache = tmp_path / "f" / "cache"
        words = f"scenario.cache_dir={str(cache)!r}: a part of that path is a file, not a directory"
    else:  # what a read-only directory answers (permission bits do not bind root, who runs CI here)
        cache.mkdir()

        def mkstemp(*a, **kw):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))

        monkeypatch.setattr(atomic.tempfile, "mkstemp", mkstemp)
        words = (f"scenario.cache_dir={str(cache)!r} is not writable (Permission denied): make it writable or "
                 f"choose another scenario.cache_dir")
    with pytest.raises(ArtifactError) as e:
        get_scenario("straight", 2, 10, None, "policy", EnvConfig(), None, cache)
    assert str(e.value) == words


# --- run directories and a full disk in Hydra's own stage ------------------------------------------
AS_NOBODY = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]


def _nobody_cannot_import_advrl() -> str | None:
    """Why the run cannot go as nobody (None: it can): as root the permission bits do not bind, so
    the test runs the CLI as nobody, who must be able to reach the interpreter and the checkout (a
    clone under a 0700 directory, such as root's home, is out of its reach)."""
    if os.geteuid() != 0:
        return None
    if not shutil.which("setpriv"):
        return "root, and no setpriv to run as nobody"
    p = subprocess.run([*AS_NOBODY, sys.executable, "-c", "import advrl"], cwd=REPO, env=ENV,
                       capture_output=True, text=True, timeout=120)
    if p.returncode != 0:
        last = (p.stderr.strip().splitlines() or ["(no output)"])[-1]
        return f"root, and nobody (uid 65534) cannot import advrl from {REPO}: {last}"
    return None


def test_a_read_only_run_dir_is_one_line():
    import tempfile
    from pathlib import Path

    why = _nobody_cannot_import_advrl()
    if why:
        pytest.skip(why)
    # as root the permission bits do not bind: the run goes as nobody then, in a directory it can reach
    base = Path(tempfile.mkdtemp(prefix="advrl-read-only-"))
    try:
        base.chmod(0o755)
        run_dir = base / "run"
        run_dir.mkdir(mode=0o555)
        p = subprocess.run([*(AS_NOBODY if os.geteuid() == 0 else []), sys.executable, "-m", "advrl.run",
                            *TINY_ROLLOUT, f"hydra.run.dir={run_dir}"], cwd=REPO, env=ENV, capture_output=True,
                           text=True, timeout=300)
        assert not [f for f in run_dir.iterdir()]
    finally:
        shutil.rmtree(base)
    assert p.returncode == 2, p.stderr[-3000:]
    assert only_line(p) == (f"advrl: error: cannot use {run_dir / 'run.log'} (Permission denied): fix its "
                            f"permissions or choose another place (the run's directory: hydra.run.dir=...)")


def test_a_run_dir_under_a_file_is_one_line(tmp_path):
    (tmp_path / "f").write_text("")
    p = run_cli([*TINY_ROLLOUT, f"hydra.run.dir={tmp_path / 'f' / 'run'}"])
    assert p.returncode == 2, p.stderr[-3000:]
    assert only_line(p) == (f"advrl: error: cannot create {tmp_path / 'f' / 'run'} (Not a directory): a file is in "
                            f"the way; choose another path (the run's directory: hydra.run.dir=...)")


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="finds the file being written via /proc")
@pytest.mark.parametrize("stage", ["hydra", "record"])
def test_a_full_disk_during_start_up_is_one_line(tmp_path, stage):
    """ENOSPC where Hydra makes the run directory (its own stage), or where the run records its
    .hydra/ files: one line naming the place, exit 2."""
    run_dir = tmp_path / "run"
    target = str(run_dir) if stage == "hydra" else ".overrides.yaml."
    code = textwrap.dedent(f"""
        import errno, os, runpy, sys
        sys.path.insert(0, {str(REPO)!r})
        from tests.reliability.test_disk_full import full_disk_fdopen
        real_mkdir, real_fdopen, full = os.mkdir, os.fdopen, full_disk_fdopen(room=10)
        def mkdir(path, *a, **kw):
            if os.fspath(path) == {target!r}:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), os.fspath(path))
            return real_mkdir(path, *a, **kw)
        def fdopen(fd, mode="r", *a, **kw):
            name = os.path.basename(os.readlink(f"/proc/self/fd/{{fd}}"))
            return (full if name.startswith({target!r}) else real_fdopen)(fd, mode, *a, **kw)
        os.mkdir, os.fdopen = mkdir, fdopen
        runpy.run_module("advrl.run", run_name="__main__")
    """)
    p = subprocess.run([sys.executable, "-c", code, *TINY_ROLLOUT, f"hydra.run.dir={run_dir}"], cwd=REPO, env=ENV,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr[-3000:]
    where = run_dir if stage == "hydra" else run_dir / ".hydra" / "overrides.yaml"
    assert only_line(p) == (f"advrl: error: disk full while writing {where} (No space left on device); the files "
                            f"already there are kept whole: free some space and run it again")


# --- Ctrl-C --------------------------------------------------------------------------------------
def interrupt(args: list[str], ready, timeout: float = 300) -> subprocess.CompletedProcess:
    """`python -m advrl.run *args`, sent SIGINT (Ctrl-C) as soon as `ready()`."""
    proc = subprocess.Popen([sys.executable, "-m", "advrl.run", *args], cwd=REPO, env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, preexec_fn=sigint_default)
    t0 = time.time()
    while not ready() and proc.poll() is None and time.time() - t0 < timeout:
        time.sleep(0.01)
    assert proc.poll() is None, "the run ended before Ctrl-C"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(args, proc.returncode, "", err)


def test_ctrl_c_ends_in_one_line_saying_how_to_resume(tmp_path, compose_cfg):
    from advrl.run import interrupted_line

    run_dir = tmp_path / "run"
    # an episode long enough that the run is still going when the signal comes, however busy the machine
    p = interrupt(["task=rollout", "rollout.episodes=1", "rollout.max_decisions=100000", "env.max_episode_steps=200000",
                   f"hydra.run.dir={run_dir}"],
                  lambda: (run_dir / "run.json").exists())
    assert p.returncode == 130, p.stderr[-3000:]
    assert only_line(p) == (f"advrl: interrupted: what {run_dir} holds is kept; to resume, run the same command "
                            f"with hydra.run.dir={run_dir}")
    # a training resumes only when asked to
    assert interrupted_line(compose_cfg(["task=train_world_model"]), run_dir).endswith(
        f"hydra.run.dir={run_dir} resume=true")
    assert interrupted_line(compose_cfg(["task=train_policy", "resume=true"]), run_dir).endswith(
        f"hydra.run.dir={run_dir}")


@pytest.mark.slow
def test_ctrl_c_then_the_same_command_resumes_the_attack_exactly(tmp_path):
    """SIGINT once the attack saved a state: exit 130 and the line; the same command resumes to the
    uninterrupted run's numbers."""
    world, cache = save_tiny_world(tmp_path / "wm"), tmp_path / "cache"
    full, stopped = tmp_path / "full", tmp_path / "stopped"
    args = [*ATTACK, "attack.iterations=6", f"world_model.checkpoint={world}", f"scenario.cache_dir={cache}"]
    from advrl.run import execute

    execute(attack_cfg(world, cache, iterations=6), full)  # the uninterrupted run (warms the cache too)
    p = interrupt([*args, f"hydra.run.dir={stopped}"], lambda: (stopped / "attack_state.pt").exists())
    assert p.returncode == 130, p.stderr[-3000:]
    assert only_line(p) == (f"advrl: interrupted: what {stopped} holds is kept; to resume, run the same command with "
                            f"hydra.run.dir={stopped}")
    assert not (stopped / "metrics.json").exists()
    p = run_cli([*args, f"hydra.run.dir={stopped}"])
    assert p.returncode == 0, p.stderr[-3000:]
    assert "resuming the attack at iteration" in p.stderr + p.stdout
    assert numbers(stopped) == numbers(full)
