"""Atomic writes, manifests and verified loading."""

from advrl.io.atomic import (
    ArtifactError,
    atomic_open,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    atomic_write_with,
    read_json,
    sha256_file,
)

__all__ = [
    "ArtifactError",
    "atomic_open",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "atomic_write_with",
    "read_json",
    "sha256_file",
]
