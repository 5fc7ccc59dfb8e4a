"""Shared by the reliability tests: run `python -m advrl.run` as a subprocess, kill it with SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from tests.conftest import REPO

ENV = {**os.environ, "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy", "HYDRA_FULL_ERROR": "0"}


def run_cli(args, cwd=REPO, timeout=600, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "advrl.run", *args], cwd=cwd, env=ENV, capture_output=True,
                          text=True, timeout=timeout, **kw)


def kill_when(args, ready: Callable[[], bool], log: Path, timeout: float = 300) -> None:
    """Start `python -m advrl.run *args`, SIGKILL its whole process group as soon as `ready()`.

    Fails (AssertionError) when the run ends on its own before `ready()` held: the kill must land
    mid-run for the test to mean anything.
    """
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "advrl.run", *args], cwd=REPO, env=ENV, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True)
        try:
            t0 = time.time()
            while not ready():
                assert proc.poll() is None, f"the run ended (rc {proc.returncode}) before the kill: {log}"
                assert time.time() - t0 < timeout, f"no checkpoint after {timeout} s: {log}"
                time.sleep(0.01)
            assert proc.poll() is None, f"the run ended (rc {proc.returncode}) before the kill: {log}"
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)  # the run and any worker it started
            proc.wait()
    assert proc.returncode == -signal.SIGKILL, (proc.returncode, log.read_text()[-3000:])


def flat_overrides(d: dict, prefix: str) -> list[str]:
    """{"vae": {"channels": [4, 8]}} -> ["<prefix>.vae.channels=[4,8]"]"""
    out = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += flat_overrides(v, f"{prefix}.{k}")
        elif isinstance(v, (list, tuple)):
            out.append(f"{prefix}.{k}=[{','.join(map(str, v))}]")
        else:
            out.append(f"{prefix}.{k}={v}")
    return out


def sigint_default() -> None:
    """`preexec_fn` for a child that a test sends Ctrl-C: SIGINT back to its default. A test runner
    started in the background by a non-interactive shell ignores SIGINT, every child inherits that,
    and Python then installs no KeyboardInterrupt handler: the signal would do nothing."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
