"""Atomic writes and manifests: a file is either absent or complete, never half-written.

Every artifact (checkpoint, shard, target, patch, metrics) is written to a temporary file in the
same directory, flushed and fsync'ed, then moved over the destination with `os.replace`, which
is atomic on POSIX. A crash, a kill or a full disk leaves the old file (or none) in place.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any


class ArtifactError(ValueError):
    """A file on disk is missing, corrupt, or not what the caller expected."""


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary sibling of `path` for writing; on success it replaces `path` atomically."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open mode={mode!r}: allowed 'w' or 'wb'")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.filename is None:
            e.filename = str(path)  # name the destination (a full disk reports no file otherwise)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def atomic_write_with(path: str | os.PathLike, writer: Callable[[IO], None]) -> None:
    """`writer(f)` writes into a binary buffer that lands at `path` atomically (e.g. torch.save, np.save)."""
    buf = io.BytesIO()
    writer(buf)
    atomic_write_bytes(path, buf.getvalue())


def check_writable_dir(path: str | os.PathLike, key: str) -> None:
    """`ArtifactError` naming the config `key` unless `path` is, or can be made, a directory this
    process can create files in (checked by creating one: permission bits do not bind root, and a
    read-only mount shows only when written)."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ArtifactError(f"{key}={str(path)!r} names a file, not a directory") from None
    except NotADirectoryError:
        raise ArtifactError(f"{key}={str(path)!r}: a part of that path is a file, not a directory") from None
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            raise
        raise ArtifactError(f"{key}={str(path)!r} cannot be created ({e.strerror or e})") from None
    try:
        fd, probe = tempfile.mkstemp(dir=path, prefix=".writable.", suffix=".tmp")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            e.filename = e.filename or str(path)
            raise
        raise ArtifactError(f"{key}={str(path)!r} is not writable ({e.strerror or e}): make it writable or "
                            f"choose another {key}") from None


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def error_summary(e: BaseException, limit: int = 200) -> str:
    """``TypeName: first line of the message`` (some errors, e.g. from an empty file, have none)."""
    first = (str(e).strip().splitlines() or [""])[0][:limit]
    return f"{type(e).__name__}: {first}" if first else type(e).__name__


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: file not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ArtifactError(f"{path}: not valid JSON ({e})") from None
    except OSError as e:
        raise ArtifactError(f"{path}: unreadable ({e.strerror or e})") from None


def read_json_object(path: str | os.PathLike) -> dict:
    """`read_json`, refusing anything but a JSON object (a list, a number) by name."""
    obj = read_json(path)
    if not isinstance(obj, dict):
        raise ArtifactError(f"{path}: holds a JSON {type(obj).__name__}, expected an object")
    return obj


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")
