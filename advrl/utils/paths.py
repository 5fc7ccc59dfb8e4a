"""Where advrl keeps what it may recompute: the user's cache directory, never the working directory."""

from __future__ import annotations

import os
import sys
from pathlib import Path

APP = "advrl"


def user_cache_dir() -> Path:
    """advrl's directory in the user's cache: ``$XDG_CACHE_HOME/advrl`` (default ``~/.cache/advrl``)
    on Linux and other Unixes, ``~/Library/Caches/advrl`` on macOS, ``%LOCALAPPDATA%\\advrl\\Cache``
    on Windows (the conventions platformdirs follows)."""
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or str(Path.home() / "AppData" / "Local")
        return Path(base) / APP / "Cache"
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches" / APP
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    # the XDG spec ignores a relative XDG_CACHE_HOME
    return (Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache") / APP
