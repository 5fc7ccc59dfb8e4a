"""A run directory on a disk with no room for run.log or TensorBoard's event file: one line naming
the file, exit status 2, and no traceback (logging's ``--- Logging error ---``, TensorBoard's
writer thread's ``Exception in thread``).

The full disk is simulated in a child process (as in test_disk_full.py): run.log's stream and
TensorBoard's event-file writes fail with ENOSPC, as the kernel's write does, naming no file. Where
this machine lets the test mount a tiny tmpfs, the slow test runs the attack on a real one.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from tests.conftest import REPO
from tests.reliability.conftest import tiny_attack
from tests.reliability.helpers import ENV, run_cli

TRACEBACKS = ("Traceback", "--- Logging error ---", "Exception in thread", "Exception ignored")


def _disk_full_line(path) -> str:
    return (f"advrl: error: disk full while writing {path} (No space left on device); the files already there are "
            f"kept whole: free some space and run it again")


def _run_on_full_disk(args, run_log: bool, tensorboard: bool) -> subprocess.CompletedProcess:
    """`python -m advrl.run *args` in a child whose writes to run.log and/or TensorBoard's event files
    fail with ENOSPC from the first byte."""
    code = textwrap.dedent(f"""
        import builtins, io, os, runpy, sys, types
        sys.path.insert(0, {str(REPO)!r})
        from tests.reliability.test_disk_full import _FullDisk
        real_open = open

        def full(target, mode):  # a file whose every write fails as on a full disk
            return _FullDisk(real_open(target, mode.replace("b", "") + "b", buffering=0), room=0)

        def log_open(target, mode="r", *a, encoding=None, errors=None, **kw):
            name = os.readlink(f"/proc/self/fd/{{target}}") if isinstance(target, int) else str(target)
            if os.path.basename(name) != "run.log" or not {run_log!r}:
                return real_open(target, mode, *a, encoding=encoding, errors=errors, **kw)
            return io.TextIOWrapper(io.BufferedWriter(full(target, mode), buffer_size=64), encoding=encoding,
                                    errors=errors)

        builtins.open = log_open  # what logging.FileHandler opens its file with

        from tensorboard.compat.tensorflow_stub.io import gfile

        def events_open(filename, mode="r", encoding=None):
            if "tfevents" in str(filename) and mode[0] in "wa" and {tensorboard!r}:
                return full(filename, mode)
            return io.open(filename, mode, encoding=encoding)

        gfile.io = types.SimpleNamespace(open=events_open)
        runpy.run_module("advrl.run", run_name="__main__")
    """)
    return subprocess.run([sys.executable, "-c", code, *args], cwd=REPO, env=ENV, capture_output=True, text=True,
                          timeout=600)


def _attack_with_tensorboard(world, cache) -> list[str]:
    """The tiny attack job, with its TensorBoard writer and no held-out conditions."""
    keep = [a for a in tiny_attack(world, cache) if not a.startswith(("logger.", "eval.robust.conditions="))]
    return [*keep, "eval.robust.conditions=0"]


def _assert_one_line(p: subprocess.CompletedProcess, line: str) -> None:
    assert p.returncode == 2, p.stderr[-3000:]
    for words in TRACEBACKS:
        assert words not in p.stderr, p.stderr[-3000:]
    assert [ln for ln in p.stderr.splitlines() if ln.startswith("advrl:")] == [line], p.stderr[-3000:]
    assert p.stderr.rstrip().splitlines()[-1] == line


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="finds the file being written via /proc")
def test_no_room_for_run_log_is_one_line_naming_it(tmp_path):
    """Every record logged fails: the run is not recorded as finished, and says why in one line."""
    run_dir = tmp_path / "run"
    p = _run_on_full_disk(["task=rollout", "rollout.episodes=1", "rollout.max_decisions=3",
                           f"hydra.run.dir={run_dir}"], run_log=True, tensorboard=False)
    _assert_one_line(p, _disk_full_line(run_dir / "run.log"))
    assert (run_dir / "rollout.json").is_file() and not (run_dir / "finished.json").exists()


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="finds the file being written via /proc")
def test_no_room_for_run_log_nor_tensorboard_is_one_line_naming_the_event_file(tmp_path, tiny_world):
    run_dir = tmp_path / "run"
    p = _run_on_full_disk([*_attack_with_tensorboard(tiny_world, tmp_path / "cache"), f"hydra.run.dir={run_dir}"],
                          run_log=True, tensorboard=True)
    events = [f for f in os.listdir(run_dir / "tb") if f.startswith("events.out.tfevents.")]
    assert len(events) == 1, os.listdir(run_dir / "tb")
    _assert_one_line(p, _disk_full_line(run_dir / "tb" / events[0]))
    assert not (run_dir / "finished.json").exists()


def _can_mount_tmpfs(where) -> bool:
    where.mkdir(parents=True, exist_ok=True)
    try:
        ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16k", "tmpfs", str(where)], capture_output=True)
    except OSError:  # no mount program
        return False
    if ok.returncode == 0:
        subprocess.run(["umount", str(where)], check=True)
    return ok.returncode == 0


@pytest.mark.slow
def test_an_attack_on_a_tiny_file_system_ends_in_one_line_naming_the_file(tmp_path, tiny_world):
    """A real tmpfs of each size, too small for the attack's files somewhere along the run (which
    file depends on the size): one line naming a file of the run directory, nothing else."""
    disk = tmp_path / "disk"
    if not _can_mount_tmpfs(disk):
        pytest.skip("mounting a tmpfs needs root (CAP_SYS_ADMIN)")
    args = _attack_with_tensorboard(tiny_world, tmp_path / "cache")
    for size in ("8k", "28k", "36k", "40k", "48k", "64k"):
        subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(disk)], check=True)
        try:
            run_dir = disk / "run"
            p = run_cli([*args, f"hydra.run.dir={run_dir}"])
            assert p.returncode == 2, (size, p.stderr[-3000:])
            for words in TRACEBACKS:
                assert words not in p.stderr, (size, p.stderr[-3000:])
            last = p.stderr.rstrip().splitlines()[-1]
            assert [ln for ln in p.stderr.splitlines() if ln.startswith("advrl:")] == [last], (size, p.stderr[-3000:])
            assert last.startswith(f"advrl: error: disk full while writing {run_dir}/"), (size, last)
            assert not (run_dir / "finished.json").exists()
        finally:
            subprocess.run(["umount", str(disk)], check=True)
