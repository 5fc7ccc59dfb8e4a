"""Atomic writes, manifests, verified loading, digests, run-directory locks and checks, finished results."""

from advrl.io.atomic import (
    ArtifactError,
    atomic_open,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    atomic_write_with,
    check_writable_dir,
    error_summary,
    read_json,
    read_json_object,
    sha256_file,
)
from advrl.io.weights import refuse_non_finite

__all__ = [
    "ArtifactError",
    "atomic_open",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "atomic_write_with",
    "check_writable_dir",
    "error_summary",
    "read_json",
    "read_json_object",
    "refuse_non_finite",
    "sha256_file",
]
