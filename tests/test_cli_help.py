"""`python -m advrl.run --help` explains the CLI: every task with its line, the main commands,
the config groups; a bare `python -m advrl.run` prints the same and runs nothing."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from advrl.config.schema import TASKS
from tests.conftest import REPO


def advrl_run(*args):
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    return subprocess.run([sys.executable, "-m", "advrl.run", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=120)


@pytest.fixture(scope="module")
def help_text():
    p = advrl_run("--help")
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout


def test_help_lists_every_task_and_the_main_commands(help_text):
    lines = help_text.splitlines()
    for task in TASKS:
        assert any(line.strip().startswith(task + " ") for line in lines), task
    assert "python -m advrl.run +experiment=straight" in help_text
    assert "--cfg job" in help_text
    experiments = sorted(f.stem for f in (REPO / "conf" / "experiment").glob("*.yaml"))
    assert {"benchmark", "left", "right", "straight", "smoke"} <= set(experiments)
    assert f"experiment: {', '.join(experiments)}" in help_text
    assert "attack:\n" not in help_text and len(lines) < 60  # not the composed config's dump


def test_a_bare_command_prints_the_help_and_runs_nothing(help_text):
    runs = REPO / "outputs" / "runs"
    before = set(runs.glob("*/*_rollout"))  # the default task's run directories
    p = advrl_run()
    assert p.returncode == 0 and p.stdout == help_text
    assert set(runs.glob("*/*_rollout")) == before


def test_the_advrl_console_script_is_the_same_cli(help_text):
    script = Path(sys.executable).parent / "advrl"
    assert script.is_file(), "pip install -e . installs the `advrl` console script"
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    p = subprocess.run([str(script), "--help"], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout == help_text
