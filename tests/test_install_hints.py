"""The CLI fits how advrl is installed: a launcher whose plugin is missing is one line with the
install command for this install (a checkout's `pip install -e`, a wheel's `pip install 'advrl[...]'`),
the paper's PPO file is looked for beside the checkout or the working directory (never inside the
environment a wheel went into), and `task` is a config group, so that `task=<TAB>` completes the tasks."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra.errors import MissingConfigException

from advrl.config.checks import ConfigError
from advrl.config.schema import TASKS
from advrl.utils import install
from tests.conftest import REPO

SCRIPT = Path(sys.executable).parent / "advrl"
WITHOUT_SUBMITIT = "import sys; sys.modules['hydra_plugins.hydra_submitit_launcher'] = None"  # as if not installed


def cli(*args, cwd=REPO, before=""):
    """`advrl <args>` in a fresh interpreter, after `before` (Python run first)."""
    code = f"{before}\nimport sys; sys.argv = ['advrl', *{list(args)!r}]\nfrom advrl.run import cli; cli()"
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=120)


def one_line(p):
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    return lines[0]


# --- launchers and extras ----------------------------------------------------------------------
def test_slurm_without_its_extra_is_one_line_with_the_install_command(tmp_path):
    p = cli("-m", "task=rollout", "hydra/launcher=slurm", f"hydra.sweep.dir={tmp_path / 's'}", before=WITHOUT_SUBMITIT)
    assert p.returncode == 2
    assert one_line(p) == ("advrl: error: hydra/launcher=slurm needs hydra-submitit-launcher (the slurm extra), "
                           "which is not installed: pip install -e '.[slurm]'")
    assert not (tmp_path / "s").exists()
    # submitit's local launcher, named directly, too; from elsewhere the hint names the checkout
    p = cli("-m", "task=rollout", "hydra/launcher=submitit_local", f"hydra.sweep.dir={tmp_path / 's'}", cwd=tmp_path,
            before=WITHOUT_SUBMITIT)
    assert p.returncode == 2 and one_line(p).endswith(f"pip install -e '.[slurm]' in the checkout {REPO}")


def test_with_the_plugin_installed_a_launcher_config_is_not_reported_missing():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    assert install.missing_launcher_line("slurm", "hydra/launcher/submitit_slurm") is None
    assert install.missing_launcher_line("nope", "hydra/launcher/nope") is None  # not a plugin's config


def test_the_install_command_fits_the_install(tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)
    assert install.install_hint("ray") == "pip install -e '.[ray]'"
    monkeypatch.chdir(tmp_path)
    assert install.install_hint("ray") == f"pip install -e '.[ray]' in the checkout {REPO}"
    monkeypatch.setattr(install, "PACKAGE_DIR", tmp_path / "site-packages" / "advrl")  # a wheel
    assert install.install_hint("slurm") == "pip install 'advrl[slurm]'"


def test_ray_without_its_extra_names_the_wheels_install_command(tmp_path, monkeypatch):
    from omegaconf import OmegaConf

    from advrl.utils import ray_launcher

    monkeypatch.setattr(ray_launcher, "plugin_installed", lambda: False)
    monkeypatch.setattr(install, "PACKAGE_DIR", tmp_path / "site-packages" / "advrl")
    with pytest.raises(ConfigError, match=r"needs ray and hydra-ray-launcher .*: pip install 'advrl\[ray\]'$"):
        ray_launcher.start_ray(OmegaConf.create({"ray": {"init": {"address": None}}}))


# --- the paper's PPO file ----------------------------------------------------------------------
def _place(root: Path) -> Path:
    f = root / "shared" / "external" / install.PAPER_PPO_FILE
    f.parent.mkdir(parents=True)
    f.write_bytes(b"weights")
    return f


def test_a_wheels_paper_ppo_is_looked_for_beside_the_working_directory_not_in_the_venv(tmp_path, monkeypatch):
    from advrl.policy.config import PolicyConfig

    monkeypatch.delenv(install.PAPER_PPO_ENV, raising=False)
    site = tmp_path / "venv" / "site-packages"
    monkeypatch.setattr(install, "PACKAGE_DIR", site / "advrl")
    work = tmp_path / "project" / "work"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    with pytest.raises(ConfigError) as err:
        PolicyConfig(name="paper_ppo").checkpoint_path()
    msg = str(err.value)
    assert "\n" not in msg and str(tmp_path / "venv") not in msg
    looked = tmp_path / "project" / "shared" / "external" / install.PAPER_PPO_FILE
    assert f"{looked} (beside the current directory {work})" in msg
    assert "policy.checkpoint=<file>" in msg and "ADVRL_PAPER_PPO=<file>" in msg
    found = _place(tmp_path / "project")
    assert PolicyConfig(name="paper_ppo").checkpoint_path() == found


def test_a_checkouts_paper_ppo_lies_beside_it_from_any_directory(tmp_path, monkeypatch):
    from advrl.world_model.data import default_policy_path

    monkeypatch.delenv(install.PAPER_PPO_ENV, raising=False)
    checkout = tmp_path / "src" / "advrl-checkout"
    (checkout / "advrl").mkdir(parents=True)
    (checkout / "pyproject.toml").write_text('[project]\nname = "advrl"\n')
    monkeypatch.setattr(install, "PACKAGE_DIR", checkout / "advrl")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"world_model\.collect\.policy_path and ADVRL_PAPER_PPO are not set and it is not "
                                          rf"at {tmp_path / 'src'}/shared/external/\S+ \(beside the checkout {checkout}\) nor"):
        default_policy_path()
    found = _place(tmp_path / "src")
    assert default_policy_path() == found
    monkeypatch.setenv(install.PAPER_PPO_ENV, str(tmp_path / "mine.pkl"))  # the variable wins, as given
    assert default_policy_path() == tmp_path / "mine.pkl"


# --- task is a config group --------------------------------------------------------------------
def test_task_tab_completes_every_task():
    assert SCRIPT.is_file(), "pip install -e . installs the `advrl` console script"
    env = {**os.environ, "COMP_LINE": "advrl task=", "COMP_POINT": str(len("advrl task="))}
    p = subprocess.run([str(SCRIPT), "-sc", "query=bash"], cwd=REPO, env=env, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert sorted(p.stdout.split()) == sorted(f"task={t}" for t in TASKS)


def test_an_experiment_sets_the_task_and_the_command_line_still_wins(compose_cfg):
    assert compose_cfg().task == "rollout"
    assert compose_cfg(["task=eval_policy"]).task == "eval_policy"
    assert compose_cfg(["+experiment=straight"]).task == "attack"
    assert compose_cfg(["+experiment=left", "task=rollout"]).task == "rollout"
    with pytest.raises(MissingConfigException) as err:
        compose_cfg(["task=dance"])
    assert set(err.value.options) == set(TASKS)


def test_an_unknown_task_or_group_option_is_one_line_naming_the_choices(tmp_path):
    p = cli("task=dance", f"hydra.run.dir={tmp_path / 'r'}")
    assert p.returncode == 2
    assert one_line(p) == f"advrl: error: task=dance is not allowed: choose one of {', '.join(sorted(TASKS))}"
    p = cli("+experiment=strait", f"hydra.run.dir={tmp_path / 'r'}")
    assert p.returncode == 2
    experiments = sorted(f.stem for f in (REPO / "conf" / "experiment").glob("*.yaml"))
    assert one_line(p) == f"advrl: error: experiment=strait is not allowed: choose one of {', '.join(experiments)}"
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("value", ["0", "true", "[]"])
def test_a_task_given_no_option_name_is_one_line_naming_the_choices(tmp_path, value):
    """Hydra's own error here is a traceback naming neither the group nor its options."""
    p = cli(f"task={value}", f"hydra.run.dir={tmp_path / 'r'}")
    assert p.returncode == 2
    assert one_line(p) == (f"advrl: error: task={value} is not allowed: task is a config group, choose one of "
                           f"{', '.join(sorted(TASKS))}")
    assert not (tmp_path / "r").exists()


def test_the_command_lines_overrides_are_found_among_hydras_flags():
    from advrl.run import command_overrides

    assert command_overrides(["-m", "task=attack,rollout", "-cn", "config", "seed=1"]) == ["task=attack,rollout", "seed=1"]
    assert command_overrides(["--multirun", "+experiment=straight", "--cfg", "job"]) == ["+experiment=straight"]
    assert command_overrides([]) == []
