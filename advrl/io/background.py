"""Errors of the writes a run makes outside its own code path: ``run.log``'s handler and
TensorBoard's event-writer thread.

Left to themselves, each prints a traceback where it happens (logging's ``--- Logging error ---``
at every record, the thread's ``Exception in thread``), and on a full disk the run's one line
ends up between them. Here they are kept instead (`note`; the thread's through `quiet_threads`)
and the run reports them in its one line: the error that ended the run, or, when none did, the
first one kept (`raise_noted`).

TensorBoard writes through its own file layer, whose write error names no file;
`name_written_file` finds the event file in the error's traceback, so that the line names it.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator

_noted: list[OSError] = []
# the functions of TensorBoard's file layer whose local `filename` is the file being written
_TENSORBOARD_GFILE = "tensorboard/compat/tensorflow_stub/io/gfile.py"


def note(error: OSError) -> None:
    """Keep `error` for the run to report (once)."""
    if not any(e is error for e in _noted):
        _noted.append(error)


def noted() -> list[OSError]:
    return list(_noted)


def clear() -> None:
    _noted.clear()


def raise_noted() -> None:
    """Raise the first error kept since `clear` (none: return)."""
    if _noted:
        raise _noted[0]


def name_written_file(error: OSError) -> OSError:
    """`error`, its `filename` set to the file TensorBoard was writing when it names none."""
    if error.filename is None:
        tb, found = error.__traceback__, None
        while tb is not None:  # outermost to innermost: the last match is the write itself
            frame = tb.tb_frame
            if frame.f_code.co_filename.replace("\\", "/").endswith(_TENSORBOARD_GFILE):
                name = frame.f_locals.get("filename")
                if isinstance(name, bytes):
                    name = name.decode("utf-8", "replace")
                found = name if isinstance(name, str) else found
            tb = tb.tb_next
        if found is not None:
            error.filename = found
    return error


@contextlib.contextmanager
def quiet_threads(reported: Callable[[BaseException], bool]) -> Iterator[None]:
    """While the block runs, a thread that dies of an OSError for which `reported(error)` holds
    (the run reports it in one line) prints no traceback: the error is kept (`note`) instead.
    Other errors go to the hook that was in place, which is put back after the block, once the
    threads that failed have ended (TensorBoard's writer thread keeps its error in `exception`
    and dies of it after the main thread has seen it: its traceback would print after the
    run's line otherwise)."""
    previous = threading.excepthook

    def hook(args) -> None:
        error = args.exc_value
        if isinstance(error, OSError) and reported(name_written_file(error)):
            note(error)
            return
        previous(args)

    threading.excepthook = hook
    try:
        yield
    finally:
        for thread in threading.enumerate():
            if thread is not threading.current_thread() and getattr(thread, "exception", None) is not None:
                thread.join(timeout=10)
        if threading.excepthook is hook:
            threading.excepthook = previous
