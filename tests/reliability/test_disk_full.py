"""A full disk while writing (simulated ENOSPC): the old file is kept whole, no temporary is left,
and `python -m advrl.run` reports it in one line with exit status 2."""

from __future__ import annotations

import errno
import io
import json
import os
import sys
import textwrap

import pytest
import torch

from advrl.io import atomic_write_json, atomic_write_with
from tests.conftest import REPO
from tests.reliability.helpers import ENV


class _FullDisk(io.RawIOBase):
    """A file that takes `room` bytes, then fails as a full disk does (a partial write first)."""

    def __init__(self, f, room: int):
        self.f, self.room = f, room

    def writable(self):
        return True

    def write(self, b):
        if len(b) > self.room:
            self.f.write(bytes(b[: self.room]))
            self.f.flush()
            self.room = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(b)
        return self.f.write(b)

    def fileno(self):
        return self.f.fileno()

    def close(self):
        self.f.close()
        super().close()


def full_disk_fdopen(room: int):
    real = os.fdopen

    def fdopen(fd, mode="r", *a, **kw):
        f = real(fd, mode, *a, **kw)
        return io.BufferedWriter(_FullDisk(f, room), buffer_size=64) if "w" in mode else f

    return fdopen


def _torch_writer(obj):
    return lambda f: torch.save(obj, f)


@pytest.mark.parametrize("write, old, new", [
    (lambda p, o: atomic_write_json(p, o), {"old": True}, {"new": True, "big": "x" * 10_000}),
    (lambda p, o: atomic_write_with(p, _torch_writer(o)), {"w": torch.zeros(3)}, {"w": torch.ones(10_000)}),
], ids=["atomic_write_json", "atomic_write_with"])
def test_disk_full_during_write_keeps_the_old_file(tmp_path, monkeypatch, write, old, new):
    p = tmp_path / "artifact"
    write(p, old)
    before = p.read_bytes()
    monkeypatch.setattr(os, "fdopen", full_disk_fdopen(room=100))  # the temporary gets 100 bytes, then ENOSPC
    with pytest.raises(OSError) as e:
        write(p, new)
    monkeypatch.undo()
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(p)  # the error names the file
    assert p.read_bytes() == before  # the old file, whole
    assert os.listdir(tmp_path) == ["artifact"]  # the partial temporary was removed
    write(p, new)  # and with room again the write goes through
    assert p.read_bytes() != before


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="finds the file being written via /proc")
def test_the_program_reports_a_full_disk_in_one_line(tmp_path):
    """`python -m advrl.run task=rollout` with no room for rollout.json: exit 2, one line naming the
    file, the old rollout.json kept, no temporary, no record of a finished run."""
    import subprocess

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "rollout.json").write_text('{"old": true}\n')
    # The child fails every write of a temporary for rollout.json (found by its name) with ENOSPC.
    code = textwrap.dedent(f"""
        import errno, io, os, runpy, sys
        sys.path.insert(0, {str(REPO)!r})
        from tests.reliability.test_disk_full import full_disk_fdopen
        full, real = full_disk_fdopen(room=10), os.fdopen
        def fdopen(fd, mode="r", *a, **kw):
            name = os.path.basename(os.readlink(f"/proc/self/fd/{{fd}}"))
            return (full if name.startswith(".rollout.json.") else real)(fd, mode, *a, **kw)
        os.fdopen = fdopen
        runpy.run_module("advrl.run", run_name="__main__")
    """)
    p = subprocess.run([sys.executable, "-c", code, "task=rollout", "rollout.episodes=1", "rollout.max_decisions=3",
                        f"hydra.run.dir={run_dir}"], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr[-3000:]
    assert "Traceback" not in p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("advrl:")]
    assert lines == [f"advrl: error: disk full while writing {run_dir / 'rollout.json'} (No space left on device); "
                     f"the files already there are kept whole: free some space and run it again"]
    assert p.stderr.rstrip().splitlines()[-1] == lines[0]
    assert json.loads((run_dir / "rollout.json").read_text()) == {"old": True}
    assert not [f for f in os.listdir(run_dir) if f.endswith(".tmp")]
    assert not (run_dir / "finished.json").exists()
    assert (run_dir / "config.yaml").is_file()  # the writes before it, with room, went through
