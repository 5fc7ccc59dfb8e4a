"""A sweep job that fails with an unexpected exception says so at once, in its run.log and on the
console, while the sweep goes on (Hydra itself reports it only once every job has run)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

from tests.conftest import REPO
from tests.reliability.helpers import ENV


def test_an_unexpected_failure_of_a_sweep_job_is_logged_with_its_traceback_at_once(tmp_path):
    code = textwrap.dedent(f"""
        import runpy, sys
        sys.path.insert(0, {str(REPO)!r})
        import advrl.tasks.rollout as rollout
        real = rollout.run
        def run(cfg, run_dir):
            if cfg.seed == 1:
                raise RuntimeError("an unexpected failure in job seed=1")
            return real(cfg, run_dir)
        rollout.run = run
        runpy.run_module("advrl.run", run_name="__main__")
    """)
    sweep = tmp_path / "sweep"
    # the basic launcher runs the jobs in this process, where the failure is patched in
    p = subprocess.run([sys.executable, "-c", code, "-m", "hydra/launcher=basic", "task=rollout", "rollout.episodes=1",
                        "rollout.max_decisions=3", "seed=1,2", f"hydra.sweep.dir={sweep}"], cwd=REPO, env=ENV,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode != 0, p.stderr[-2000:] + p.stdout[-2000:]
    log = (sweep / "0" / "run.log").read_text()
    assert f"job {sweep / '0'} failed" in log and "RuntimeError: an unexpected failure in job seed=1" in log
    assert "Traceback" in log
    # the other job ran to its end, after the failure was logged
    assert (sweep / "1" / "rollout.json").is_file()
    # on the console (Hydra's log handler) before the next job's lines, not only in the final report
    console = p.stdout if f"job {sweep / '0'} failed" in p.stdout else p.stderr
    assert console.index(f"job {sweep / '0'} failed") < console.index("seed 2: return")
