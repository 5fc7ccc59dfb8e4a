"""What a run directory must be before a run writes in it: free of links, and one task's.

No write of a run follows a link. A link planted in a copied-in run directory (``run.lock`` or
``run.log`` pointing at a file elsewhere, ``tb/`` at a directory elsewhere) would have the run
truncate, append to or fill files outside its directory. The files a run opens itself
(``run.lock``, ``run.log``) are opened with ``O_NOFOLLOW`` on their last component
(`open_no_follow`); every other entry is checked before the run writes anything
(`refuse_links`): a link anywhere inside the run directory is refused in one line (everything in
it is a run's to write; the atomic writes replace a link at a file, but write into a linked
directory). The run directory itself and the directories above it may be links (``/tmp`` is
one on macOS): they are not checked.

A run directory belongs to one task (`check_task`): its ``config.yaml``, ``run.json``, ``.hydra/``
and ``finished.json`` record that task's run, which another task run there would overwrite.
"""

from __future__ import annotations

import errno
import logging
import os
from pathlib import Path

from advrl.io.atomic import ArtifactError

# the errno of an O_NOFOLLOW open whose last component is a link (FreeBSD: EMLINK)
LINK_ERRNOS = (errno.ELOOP, errno.EMLINK)
# where a run records its task, the first found being the one read (.hydra/ is written first)
TASK_RECORDS = (".hydra/config.yaml", "config.yaml")


class LinkRefused(ArtifactError):
    """A run would write through a symbolic link."""


class RunDirTaken(ArtifactError):
    """The run directory holds another task's run."""


def link_refused(path: str | os.PathLike) -> LinkRefused:
    """The one-line refusal of the link at `path` (naming where it points)."""
    try:
        target = f" (to {os.readlink(path)})"
    except OSError:
        target = ""
    return LinkRefused(f"{path} is a symbolic link{target}: a run writes nothing through a link, which could lead "
                       f"out of its directory: remove the link, or give this run another directory "
                       f"(hydra.run.dir=...)")


def open_no_follow(path: str | os.PathLike, flags: int, mode: int = 0o644) -> int:
    """`os.open(path, flags | O_NOFOLLOW, mode)`; `LinkRefused` when `path` is a link."""
    try:
        return os.open(path, flags | os.O_NOFOLLOW, mode)
    except OSError as e:
        if e.errno in LINK_ERRNOS and os.path.islink(path):
            raise link_refused(path) from None
        raise


def refuse_links(run_dir: str | os.PathLike) -> None:
    """`LinkRefused` naming the first link found inside `run_dir` (at any depth, not followed)."""
    for parent, dirs, files in os.walk(run_dir, followlinks=False):
        for name in sorted(dirs + files):  # os.walk lists a link to a directory among `dirs`
            path = os.path.join(parent, name)
            if os.path.islink(path):
                raise link_refused(path)


def recorded_task(run_dir: str | os.PathLike) -> tuple[str, Path] | None:
    """(the task `run_dir` holds a run of, the file that records it), or None when it holds none."""
    from omegaconf import OmegaConf

    for name in TASK_RECORDS:
        path = Path(run_dir) / name
        if not path.is_file():
            continue
        try:
            record = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
        except Exception as e:  # not YAML, not UTF-8, unreadable
            raise ArtifactError(f"{path}: not a readable run record ({type(e).__name__}), so it is not known which "
                                f"task's run directory {run_dir} is: give this run another directory "
                                f"(hydra.run.dir=...)") from None
        task = record.get("task") if isinstance(record, dict) else None
        if not isinstance(task, str):
            raise ArtifactError(f"{path}: records no task, so it is not known which task's run directory "
                                f"{run_dir} is: give this run another directory (hydra.run.dir=...)")
        return task, path
    return None


def check_task(run_dir: str | os.PathLike, task: str) -> None:
    """`RunDirTaken` (one line) when `run_dir` holds a run of a task other than `task`."""
    found = recorded_task(run_dir)
    if found is not None and found[0] != task:
        raise RunDirTaken(f"{run_dir} holds a task={found[0]} run ({found[1]}): a run directory belongs to one "
                          f"task; give this task={task} run another directory (hydra.run.dir=...)")


class RunLogHandler(logging.FileHandler):
    """The handler of ``run.log`` (conf/hydra/default.yaml): opened with ``O_NOFOLLOW`` (a link
    there is refused in one line), and a write that fails with an OSError (a full disk) turns it
    off and is kept for the run to report in its one line (`advrl.io.background`), instead of
    logging's ``--- Logging error ---`` traceback at every record."""

    def __init__(self, filename, mode: str = "a", encoding: str | None = None, delay: bool = False,
                 errors: str | None = None):
        self.failed = False
        super().__init__(filename, mode, encoding=encoding, delay=delay, errors=errors)

    def _open(self):
        if self.mode not in ("a", "w"):
            raise ValueError(f"RunLogHandler mode={self.mode!r}: allowed 'a' or 'w'")
        flags = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if self.mode == "a" else os.O_TRUNC)
        fd = open_no_follow(self.baseFilename, flags)
        return self._builtin_open(fd, self.mode, encoding=self.encoding, errors=self.errors)

    def emit(self, record: logging.LogRecord) -> None:
        if not self.failed:
            super().emit(record)

    def handleError(self, record: logging.LogRecord) -> None:
        import sys

        from advrl.io import background

        error = sys.exc_info()[1]
        if not isinstance(error, OSError):
            super().handleError(record)
            return
        if error.filename is None:
            error.filename = self.baseFilename  # a failed write names no file
        background.note(error)
        self.failed = True
        stream, self.stream = self.stream, None
        if stream is not None:
            try:
                stream.close()
            except OSError:  # its buffered record cannot be written either
                pass

    def flush(self) -> None:
        if not self.failed:
            super().flush()
