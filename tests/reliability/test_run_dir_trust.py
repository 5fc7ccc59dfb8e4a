"""Nothing from a copied run directory runs code, no write of a run follows a link, a run directory
belongs to one task, and TensorBoard's subdirectory stays inside the run directory."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest
from omegaconf import OmegaConf

from advrl.config.schema import ConfigError
from advrl.io import ArtifactError
from advrl.io.lock import LOCK_FILE, run_dir_lock
from advrl.io.run_dir import LinkRefused, RunDirTaken, check_task, refuse_links
from tests.reliability.helpers import run_cli

TINY_ROLLOUT = ["task=rollout", "rollout.episodes=1", "rollout.max_decisions=3"]
PLANTED_MODULE = "advrl_planted_policy_module"


def _link_line(path, target) -> str:
    return (f"advrl: error: {path} is a symbolic link (to {target}): a run writes nothing through a link, which "
            f"could lead out of its directory: remove the link, or give this run another directory (hydra.run.dir=...)")


# --- a stored policy._target_ -------------------------------------------------------------------
def _attack_run(path, compose_cfg, target: str, args: dict):
    """A task=attack run directory whose config.yaml names a custom policy `target` called with `args`."""
    path.mkdir()
    cfg = compose_cfg(["+experiment=straight", "policy=custom", f"policy._target_={target}"])
    cfg = OmegaConf.to_container(cfg, resolve=True)
    cfg["policy"]["args"] = args
    OmegaConf.save(OmegaConf.create(cfg), path / "config.yaml")
    np.save(path / "patch.npy", np.zeros(tuple(cfg["attack"]["patch_hw"]), np.float32))
    return path


@pytest.fixture
def planted(tmp_path, monkeypatch):
    """A module on sys.path whose import leaves a marker file (top-level code of a named module)."""
    marker = tmp_path / "imported"
    (tmp_path / f"{PLANTED_MODULE}.py").write_text(f"open({str(marker)!r}, 'w').close()\nPolicy = dict\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield marker
    sys.modules.pop(PLANTED_MODULE, None)


def test_robustness_runs_no_policy_target_that_a_run_directory_names(tmp_path, compose_cfg, typed_cfg, planted):
    """`shutil.copyfile` with paths from the stored config would write outside the run directory;
    a planted module would run its top-level code on import: neither happens, one line names it."""
    import advrl.tasks.robustness as robustness

    secret, copied = tmp_path / "secret", tmp_path / "elsewhere" / "copied"
    secret.write_text("secret")
    copied.parent.mkdir()
    for run, target in ((_attack_run(tmp_path / "copy", compose_cfg, "shutil.copyfile",
                                     {"src": str(secret), "dst": str(copied)}), "shutil.copyfile"),
                        (_attack_run(tmp_path / "module", compose_cfg, f"{PLANTED_MODULE}.Policy", {}),
                         f"{PLANTED_MODULE}.Policy")):
        cfg = typed_cfg(["task=robustness", f"robustness.run_dir={run}"])
        want = (f"{run / 'config.yaml'} names policy._target_={target!r}, code that task=robustness would import and "
                f"run: if you trust it, name it yourself (policy._target_={target}) or set "
                f"robustness.trust_policy_target=true")
        for step in (robustness.input_digests, lambda c: robustness.run(c, tmp_path / "out")):
            with pytest.raises(ConfigError) as e:
                step(cfg)
            assert str(e.value) == want
    assert not copied.exists() and not planted.exists() and PLANTED_MODULE not in sys.modules


def test_a_stored_policy_target_is_read_when_named_again_or_trusted(tmp_path, compose_cfg, typed_cfg):
    from advrl.tasks.robustness import read_trusted_run

    run = _attack_run(tmp_path / "run", compose_cfg, "advrl.policy.custom.ShippedA2C", {})
    for overrides in (["policy._target_=advrl.policy.custom.ShippedA2C"], ["robustness.trust_policy_target=true"]):
        src, acfg, patch, _ = read_trusted_run(typed_cfg(["task=robustness", f"robustness.run_dir={run}", *overrides]))
        assert src == run and acfg.policy._target_ == "advrl.policy.custom.ShippedA2C" and patch.shape == (25, 30)
    with pytest.raises(ConfigError, match="names policy._target_='advrl.policy.custom.ShippedA2C'"):
        read_trusted_run(typed_cfg(["task=robustness", f"robustness.run_dir={run}",
                                    "policy._target_=advrl.policy.custom.Other"]))


def test_the_cli_refuses_a_stored_policy_target_in_one_line(tmp_path, compose_cfg):
    secret, copied = tmp_path / "secret", tmp_path / "copied"
    secret.write_text("secret")
    run = _attack_run(tmp_path / "attack", compose_cfg, "shutil.copyfile", {"src": str(secret), "dst": str(copied)})
    p = run_cli(["task=robustness", f"robustness.run_dir={run}", f"hydra.run.dir={tmp_path / 'robustness'}"])
    assert p.returncode == 2, p.stderr[-3000:]
    assert "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines()[-1].startswith(f"advrl: error: {run / 'config.yaml'} names "
                                                        f"policy._target_='shutil.copyfile', code that")
    assert not copied.exists()


# --- links ---------------------------------------------------------------------------------------
def test_a_lock_file_that_is_a_link_is_refused_and_its_target_kept(tmp_path):
    outside = tmp_path / "outside"
    outside.write_text("keep me")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / LOCK_FILE).symlink_to(outside)
    with pytest.raises(LinkRefused) as e, run_dir_lock(run_dir):
        pass
    assert f"advrl: error: {e.value}" == _link_line(run_dir / LOCK_FILE, outside)
    assert outside.read_text() == "keep me"


def test_links_inside_the_run_directory_are_refused_not_the_ones_above_it(tmp_path):
    real = tmp_path / "real"
    (real / "tb").mkdir(parents=True)
    (real / "tb" / "events").write_text("")
    linked = tmp_path / "linked"
    linked.symlink_to(real, target_is_directory=True)
    refuse_links(linked)  # the run directory reached through a link: its own files are its own
    (real / "tb" / "csv").symlink_to(tmp_path / "elsewhere")  # dangling too
    with pytest.raises(LinkRefused, match=f"^{linked / 'tb' / 'csv'} is a symbolic link"):
        refuse_links(linked)


@pytest.mark.parametrize("name, kind", [("run.lock", "file"), ("run.log", "file"), ("run.log", "dangling"),
                                        ("tb", "dir"), (".hydra", "dir")])
def test_a_run_writes_nothing_through_a_link_in_its_directory(tmp_path, name, kind):
    """run.lock (truncated), run.log (appended to, created), tb/ and .hydra/ (written into): each a
    link out of the run directory is refused in one line, and what it points to is left as it was."""
    run_dir, outside = tmp_path / "run", tmp_path / "outside"
    run_dir.mkdir()
    if kind == "file":
        outside.write_text("keep me")
    elif kind == "dir":
        outside.mkdir()
    (run_dir / name).symlink_to(outside, target_is_directory=kind == "dir")
    p = run_cli([*TINY_ROLLOUT, f"hydra.run.dir={run_dir}"])
    assert p.returncode == 2, p.stderr[-3000:]
    assert p.stderr.strip().splitlines() == [_link_line(run_dir / name, outside)]
    if kind == "file":
        assert outside.read_text() == "keep me"
    elif kind == "dir":
        assert os.listdir(outside) == []
    else:
        assert not outside.exists()
    assert not (run_dir / "config.yaml").exists() and not (run_dir / "rollout.json").exists()


# --- logger.subdir --------------------------------------------------------------------------------
@pytest.mark.parametrize("subdir, words", [("/tmp/tb", "is an absolute path"), ("../tb", "leads out of the run directory"),
                                           ("logs/../../tb", "leads out of the run directory"), ("", "is empty")])
def test_a_tensorboard_subdir_out_of_the_run_directory_is_refused(typed_cfg, subdir, words):
    with pytest.raises(ConfigError) as e:
        typed_cfg([f"logger.subdir={subdir}"])
    assert str(e.value).startswith(f"logger.subdir={subdir!r} {words}")
    assert "allowed a relative path inside" in str(e.value)


def test_a_tensorboard_subdir_inside_the_run_directory_is_taken(typed_cfg):
    assert typed_cfg(["logger.subdir=logs/tb"]).logger.subdir == "logs/tb"


# --- one task per run directory -----------------------------------------------------------------------
def test_another_task_in_a_finished_runs_directory_refuses_and_writes_nothing(tmp_path):
    """A finished attack's directory: task=rollout there refuses in one line, its record untouched."""
    run_dir = tmp_path / "attack"
    (run_dir / ".hydra").mkdir(parents=True)
    files = {"config.yaml": "task: attack\nseed: 0\n", ".hydra/config.yaml": "task: attack\nseed: 0\n",
             ".hydra/overrides.yaml": "- +experiment=straight\n", "run.json": '{"command": "attack"}\n',
             "metrics.json": "{}\n", "finished.json": '{"task": "attack", "file": "metrics.json"}\n'}
    for name, text in files.items():
        (run_dir / name).write_text(text)
    p = run_cli([*TINY_ROLLOUT, f"hydra.run.dir={run_dir}"])
    assert p.returncode == 2, p.stderr[-3000:]
    assert p.stderr.strip().splitlines() == [
        f"advrl: error: {run_dir} holds a task=attack run ({run_dir / '.hydra' / 'config.yaml'}): a run directory "
        f"belongs to one task; give this task=rollout run another directory (hydra.run.dir=...)"]
    for name, text in files.items():
        assert (run_dir / name).read_text() == text, name
    assert not (run_dir / "rollout.json").exists()


def test_the_same_task_may_run_again_in_its_directory(tmp_path):
    (tmp_path / "config.yaml").write_text("task: rollout\n")
    check_task(tmp_path, "rollout")
    check_task(tmp_path / "empty", "attack")  # nothing recorded yet
    with pytest.raises(RunDirTaken, match=f"^{tmp_path} holds a task=rollout run"):
        check_task(tmp_path, "attack")
    (tmp_path / "config.yaml").write_bytes(b"\xff\xfe: [")
    with pytest.raises(ArtifactError, match="config.yaml: not a readable run record"):
        check_task(tmp_path, "rollout")
