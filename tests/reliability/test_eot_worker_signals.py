"""attack.eot.workers under signals and limits: Ctrl-C is the attack's process's one line (the
workers print nothing of their own); a dead worker is one line naming the signal; the shared
frames a SIGKILL of the whole group leaves are removed by the next start; no more workers are
started than an iteration has conditions or the machine has cores, said once."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys

import pytest

import advrl.attack.eot_workers as W
from advrl.attack.eot_workers import SEGMENT_PREFIX, SHM_DIR, SimulatorWorkers, WorkerError
from advrl.run import error_line
from tests.conftest import REPO
from tests.reliability.helpers import ENV, sigint_default

needs_shm = pytest.mark.skipif(not SHM_DIR.is_dir(), reason="no /dev/shm: the segments cannot be listed")


# --- how many workers -------------------------------------------------------------------------------
@pytest.mark.parametrize("requested, samples, cores, started, said", [
    (64, 2, 16, 2, "attack.eot.workers=64: 2 worker processes, at most one per condition of an iteration "
                   "(attack.eot.samples=2) and one per core (16 here)"),
    (64, 8, 4, 4, "attack.eot.workers=64: 4 worker processes"),
    (4, 8, 1, 1, "attack.eot.workers=4: no worker processes (pass 1 in the attack's process)"),
    (2, 8, 4, 2, None),
])
def test_workers_are_capped_at_the_conditions_and_the_cores_saying_so_once(monkeypatch, caplog, requested, samples,
                                                                          cores, started, said):
    monkeypatch.setattr(W, "usable_cores", lambda: cores)
    caplog.set_level(logging.INFO, logger=W.__name__)
    assert W.worker_processes(requested, samples) == started
    lines = [r.getMessage() for r in caplog.records]
    if said is None:
        assert lines == []
    else:
        assert len(lines) == 1 and lines[0].startswith(said), lines


# --- a worker that died -----------------------------------------------------------------------------
class DeadProcess:
    def __init__(self, exitcode):
        self.exitcode = exitcode

    def join(self, timeout=None):
        pass


@pytest.mark.parametrize("exitcode, how", [(-signal.SIGKILL, "killed by SIGKILL"), (1, "exit code 1")])
def test_a_dead_worker_is_one_line_naming_how_it_died(exitcode, how):
    workers = object.__new__(SimulatorWorkers)
    workers._procs = [DeadProcess(0), DeadProcess(exitcode)]
    e = workers._died(1)
    assert isinstance(e, WorkerError) and str(e) == f"simulator worker 1 died ({how})"
    assert error_line(e) == f"advrl: error: simulator worker 1 died ({how})"
    # a worker's own error comes back as its line, and is one line too
    own = WorkerError("simulator worker 0: PolicyError: policy._target_='x.P': act on a (2, 4, 96, 96) frame stack ...")
    assert error_line(own) == f"advrl: error: {own}"


# --- the shared frames of a killed group ------------------------------------------------------------
KILLED = """
import os, signal
from advrl.attack.eot_workers import _Frames

frames = _Frames((1, 2, 3, 4))
print(" ".join(frames.names.values()), flush=True)
os.killpg(0, signal.SIGKILL)  # the whole group, the resource tracker included: no code of ours runs
"""


def killed_groups_segments() -> list[str]:
    """The shared frames of a process that made them and was killed with its group."""
    p = subprocess.run([sys.executable, "-c", KILLED], cwd=REPO, env=ENV, capture_output=True, text=True,
                       timeout=300, start_new_session=True)
    assert p.returncode == -signal.SIGKILL, p.stderr[-3000:]
    return p.stdout.split()


@needs_shm
def test_a_killed_groups_shared_frames_are_named_by_their_owner_and_removed_once_it_is_gone():
    from multiprocessing import shared_memory

    names = killed_groups_segments()
    assert len(names) == 3 and all(n.startswith(SEGMENT_PREFIX) for n in names), names
    owner = {n[len(SEGMENT_PREFIX):].partition("_")[0] for n in names}
    assert len(owner) == 1 and owner.pop().isdigit()
    assert all((SHM_DIR / n).exists() for n in names)  # nothing of the killed run removed them
    live = shared_memory.SharedMemory(create=True, size=16, name=f"{SEGMENT_PREFIX}{os.getpid()}_live")
    try:
        removed = W.remove_stale_segments()
        assert set(names) <= set(removed) and live.name not in removed
        assert not any((SHM_DIR / n).exists() for n in names) and (SHM_DIR / live.name).exists()
    finally:
        live.close()
        live.unlink()


# --- Ctrl-C with the workers running ----------------------------------------------------------------
ATTACK = """
import sys, time
import advrl
from advrl.attack.patch_attack import PhysicalPatchAttack

try:
    with PhysicalPatchAttack(advrl.compose(*sys.argv[1:])) as attack:
        print("workers", attack.workers.workers if attack.workers else 1, flush=True)
        time.sleep(300)
except KeyboardInterrupt:
    print("interrupted", file=sys.stderr)
    sys.exit(130)
"""


@pytest.mark.slow  # a real attack with two workers, Ctrl-C to the group: ~30 s
@needs_shm
@pytest.mark.skipif(W.usable_cores() < 2, reason="one core: no worker processes are started")
def test_ctrl_c_is_the_attacks_one_line_and_a_start_removes_a_killed_runs_frames(tmp_path, tiny_world):
    """64 workers asked for, 2 conditions an iteration: 2 started (said once). Their start removes
    the frames a killed run left; Ctrl-C to the whole group: no worker prints a traceback."""
    from tests.reliability.conftest import tiny_attack

    stale = killed_groups_segments()
    args = [*tiny_attack(tiny_world, tmp_path / "cache"), "attack.eot.samples=2", "attack.eot.starts=2",
            "attack.eot.workers=64", "attack.select=loss"]
    proc = subprocess.Popen([sys.executable, "-c", ATTACK, *args], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=sigint_default)
    try:
        ready = proc.stdout.readline()
        assert ready.split() == ["workers", "2"], (ready, proc.stderr.read() if proc.poll() is not None else "")
        assert not any((SHM_DIR / n).exists() for n in stale)  # removed by the workers' start
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err[-3000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    assert err.strip().splitlines()[-1] == "interrupted", err[-3000:]
    assert err.count("attack.eot.workers=64: 2 worker processes") == 1, err[-3000:]
