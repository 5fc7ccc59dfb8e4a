"""One run per directory: a second run refuses in one line and touches nothing of the first's; a
lock left by a killed run is taken over, saying so."""

from __future__ import annotations

import fcntl
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from advrl.io.lock import LOCK_FILE, RunDirBusy, run_dir_lock
from tests.conftest import REPO
from tests.reliability.helpers import run_cli

TINY_ROLLOUT = ["task=rollout", "rollout.episodes=1", "rollout.max_decisions=3"]


def test_a_held_directory_is_refused_and_released_after(tmp_path):
    with run_dir_lock(tmp_path):
        record = (tmp_path / LOCK_FILE).read_text()
        assert record.startswith(f"pid {os.getpid()} on ")
        with pytest.raises(RunDirBusy) as e, run_dir_lock(tmp_path):
            pass
        assert str(e.value) == (f"{tmp_path} is in use by another run ({record.strip()}): wait for it to end, or "
                                f"give this run another directory (hydra.run.dir=...)")
    assert (tmp_path / LOCK_FILE).read_text() == ""  # released cleanly: nothing to take over
    with run_dir_lock(tmp_path):
        pass


def test_the_lock_of_a_killed_run_is_taken_over(tmp_path, caplog):
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(REPO)!r})
        from advrl.io.lock import run_dir_lock
        with run_dir_lock({str(tmp_path)!r}):
            print("locked", flush=True)
            time.sleep(600)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(RunDirBusy, match="is in use by another run"), run_dir_lock(tmp_path):
            pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with caplog.at_level(logging.WARNING, logger="advrl"), run_dir_lock(tmp_path):
        assert (tmp_path / LOCK_FILE).read_text().startswith(f"pid {os.getpid()} ")
    assert f"taking over the lock of a run that ended without releasing it (pid {holder.pid} " in caplog.text


def test_a_lock_held_by_what_a_dead_run_left_running_says_so(tmp_path):
    """A dead run's forked workers keep its lock: the refusal says the run ended, not that it runs."""
    import socket

    fd = os.open(tmp_path / LOCK_FILE, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.write(fd, f"pid 999999999 on {socket.gethostname()} since 2026-01-01T00:00:00\n".encode())
        with pytest.raises(RunDirBusy, match="locked by processes left over from a run that ended"), \
                run_dir_lock(tmp_path):
            pass
    finally:
        os.close(fd)


def test_a_second_run_in_a_held_directory_refuses_in_one_line_and_writes_nothing(tmp_path):
    run_dir = tmp_path / "run"
    first = run_cli([*TINY_ROLLOUT, f"hydra.run.dir={run_dir}"])
    assert first.returncode == 0, first.stderr[-2000:]
    files = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file() and p.name != "run.log"}
    with run_dir_lock(run_dir):  # the first run, still running
        t0 = time.time()
        p = run_cli([*TINY_ROLLOUT, "rollout.max_decisions=4", f"hydra.run.dir={run_dir}"])
        record = (run_dir / LOCK_FILE).read_text().strip()
    assert p.returncode == 2, p.stderr[-2000:]
    assert "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines()[-1] == (f"advrl: error: {run_dir} is in use by another run ({record}): wait "
                                                 f"for it to end, or give this run another directory (hydra.run.dir=...)")
    for path, data in files.items():  # its config.yaml, .hydra/overrides.yaml, run.json, result: the first run's
        if path.name != LOCK_FILE:
            assert path.read_bytes() == data, path
    assert time.time() - t0 < 120


def test_a_file_system_without_locks_runs_unlocked_saying_so(tmp_path, monkeypatch, caplog):
    import errno

    def flock(fd, op):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(fcntl, "flock", flock)
    with caplog.at_level(logging.WARNING, logger="advrl"), run_dir_lock(tmp_path):
        pass
    assert f"{tmp_path}: its file system takes no locks (No locks available): this run goes unlocked" in caplog.text
