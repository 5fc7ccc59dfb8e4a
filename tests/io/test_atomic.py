"""Atomic writes: a crash or a full disk leaves the old file whole and no temporary behind."""

from __future__ import annotations

import errno
import json
import os

import pytest

from advrl.io import ArtifactError, atomic_open, atomic_write_json, read_json, sha256_file


def test_write_then_read_back(tmp_path):
    p = tmp_path / "sub" / "m.json"
    atomic_write_json(p, {"a": 1})
    assert read_json(p) == {"a": 1}
    assert len(sha256_file(p)) == 64
    assert os.listdir(p.parent) == ["m.json"]


def test_disk_full_keeps_the_old_file(tmp_path, monkeypatch):
    p = tmp_path / "metrics.json"
    atomic_write_json(p, {"old": True})

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space left"):
        atomic_write_json(p, {"new": True, "big": "x" * 10000})
    monkeypatch.undo()
    assert json.loads(p.read_text()) == {"old": True}
    assert os.listdir(tmp_path) == ["metrics.json"]  # no temporary left behind


def test_exception_inside_writer_leaves_nothing(tmp_path):
    p = tmp_path / "patch.npy"
    with pytest.raises(RuntimeError):
        with atomic_open(p) as f:
            f.write(b"half")
            raise RuntimeError("killed")
    assert not p.exists() and os.listdir(tmp_path) == []


def test_read_json_names_the_bad_file(tmp_path):
    with pytest.raises(ArtifactError, match="not found"):
        read_json(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"a": ')
    with pytest.raises(ArtifactError, match="bad.json: not valid JSON"):
        read_json(bad)
