"""The console script `advrl`, run from outside the checkout: `task=rollout rollout.actor=expert`
drives the track, and run.json records the command as typed (`advrl ...`, `python -m advrl.run ...`)
and the commit of the checkout advrl runs from, whatever the working directory."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import REPO

SCRIPT = Path(sys.executable).parent / "advrl"


def run(command, cwd):
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    env.pop("ADVRL_PROGRAM", None)
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def test_the_expert_rollout_through_the_console_script_records_advrl_and_the_checkouts_commit(tmp_path):
    assert SCRIPT.is_file(), "pip install -e . installs the `advrl` console script"
    out = tmp_path / "expert"
    p = run([str(SCRIPT), "task=rollout", "rollout.actor=expert", "rollout.episodes=1", "rollout.max_decisions=60",
             f"hydra.run.dir={out}"], cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads((out / "rollout.json").read_text())
    assert summary["actor"] == "expert" and summary["episodes"][0]["decisions"] == 60
    # the expert follows the road, collecting tiles (a random actor's return stays near 0)
    assert summary["episodes"][0]["return"] > 40, summary["episodes"][0]
    record = json.loads((out / "run.json").read_text())
    assert record["command"] == f"advrl hydra.run.dir={out} task=rollout rollout.actor=expert rollout.episodes=1 " \
                                "rollout.max_decisions=60"
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True)
    if head.returncode == 0:  # a git checkout (a source tree without .git records "not a git checkout")
        assert record["git"]["commit"] == head.stdout.strip() and record["git"]["checkout"] == str(REPO)


def test_python_m_advrl_run_records_itself(tmp_path):
    out = tmp_path / "r"
    p = run([sys.executable, "-m", "advrl.run", "task=rollout", "rollout.episodes=1", "rollout.max_decisions=1",
             f"hydra.run.dir={out}"], cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads((out / "run.json").read_text())["command"].startswith("python -m advrl.run hydra.run.dir=")
