"""One run per directory: an advisory lock on ``<run dir>/run.lock``, held while the run lasts.

Two runs in one directory (a sweep re-launched into its fixed sweep directory while the first is
still running) would leave a mix of both runs' files. The lock is `fcntl.flock` on the lock
file: the kernel releases it when its holder ends, however it ends, so a killed run leaves no
lock behind, only its record in the file (pid, host, start time), which the next run reports and
takes over. A run that ends normally empties the file. The file itself stays: removing it would
let a third run lock a new file while a second still waits on the old one. A link at the lock
file is refused in one line (`advrl.io.run_dir`): truncating it would empty the file it points to.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

from advrl.io.atomic import ArtifactError
from advrl.io.run_dir import open_no_follow

LOCK_FILE = "run.lock"
NO_LOCKS = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP)  # a file system without flock (some network ones)
log = logging.getLogger("advrl")


class RunDirBusy(ArtifactError):
    """Another run holds the run directory."""


def _holder(fd: int) -> str:
    return os.pread(fd, 4096, 0).decode("utf-8", "replace").strip()


def _pid_alive(record: str) -> bool | None:
    """Whether the process a lock record names still runs (None: another host, or no pid in it)."""
    parts = record.split()
    if len(parts) < 4 or parts[0] != "pid" or not parts[1].isdigit() or parts[3] != socket.gethostname():
        return None
    try:
        os.kill(int(parts[1]), 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by someone else
        return True
    return True


@contextlib.contextmanager
def run_dir_lock(run_dir: str | os.PathLike) -> Iterator[None]:
    """Hold `run_dir`'s lock for the block; `RunDirBusy` (one line) when another run holds it."""
    run_dir = Path(run_dir)
    path = run_dir / LOCK_FILE
    # not inherited by programs it starts (PEP 446); a link there is refused (it would truncate its target)
    fd = open_no_follow(path, os.O_RDWR | os.O_CREAT, 0o644)
    locked = False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno in NO_LOCKS:
                log.warning("%s: its file system takes no locks (%s): this run goes unlocked", run_dir, e.strerror)
                yield
                return
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            holder = _holder(fd) or "a process that has not written its record yet"
            if _pid_alive(holder) is False:  # its children (forked workers) still hold the lock
                raise RunDirBusy(f"{run_dir} is locked by processes left over from a run that ended ({holder}): "
                                 f"end them, or give this run another directory (hydra.run.dir=...)") from None
            raise RunDirBusy(f"{run_dir} is in use by another run ({holder}): wait for it to end, or give this "
                             f"run another directory (hydra.run.dir=...)") from None
        locked = True
        left = _holder(fd)
        if left:  # the lock was free, yet a record remained: its run was killed before it could empty the file
            log.warning("%s: taking over the lock of a run that ended without releasing it (%s)", run_dir, left)
        record = f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%dT%H:%M:%S%z')}\n"
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, record.encode(), 0)
        except OSError as e:  # a full disk: name the file
            e.filename = e.filename or str(path)
            raise
        yield
    finally:
        if locked:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)  # ended normally: no record left to take over
        os.close(fd)  # releases the lock
