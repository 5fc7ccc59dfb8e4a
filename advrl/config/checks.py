"""One-line config checks: each failure names the key, the bad value and what is allowed."""

from __future__ import annotations

import math
from typing import Any


class ConfigError(ValueError):
    """A config value is of the wrong kind or out of range."""


# --- small checks, one line each ---------------------------------------------------------------
def check_choice(key: str, value: Any, allowed: tuple) -> None:
    if value not in allowed:
        raise ConfigError(f"{key}={value!r} is not allowed: choose one of {', '.join(map(str, allowed))}")


def check_int(key: str, value: Any, lo: int | None = None, hi: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{key}={value!r} must be an integer")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{key}={value!r} is out of range: allowed {_range(lo, hi)}")


def check_float(key: str, value: Any, lo: float | None = None, hi: float | None = None,
                lo_open: bool = False, hi_open: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key}={value!r} must be a number")
    if not math.isfinite(value):
        raise ConfigError(f"{key}={value!r} must be a finite number")
    bad_lo = lo is not None and (value <= lo if lo_open else value < lo)
    bad_hi = hi is not None and (value >= hi if hi_open else value > hi)
    if bad_lo or bad_hi:
        raise ConfigError(f"{key}={value!r} is out of range: allowed {_inequality(key, lo, hi, lo_open, hi_open)}")


def check_seeds(key: str, seeds: Any) -> None:
    if len(seeds) == 0:
        raise ConfigError(f"{key}=[] is empty: give at least one integer seed")
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise ConfigError(f"{key} contains {s!r}: seeds must be non-negative integers")


def check_inside(key: str, value: Any) -> None:
    """`value` names a place inside the run directory: a relative path without `..` (a path that
    leads out of it would put the run's files elsewhere)."""
    from pathlib import PurePosixPath

    if not isinstance(value, str):
        raise ConfigError(f"{key}={value!r} must be a string: a relative path inside the run directory (e.g. tb)")
    if not value.strip():
        raise ConfigError(f"{key}={value!r} is empty: allowed a relative path inside the run directory (e.g. tb)")
    if PurePosixPath(value).is_absolute():
        raise ConfigError(f"{key}={value!r} is an absolute path: allowed a relative path inside the run directory "
                          f"(e.g. tb)")
    if ".." in PurePosixPath(value.replace("\\", "/")).parts:
        raise ConfigError(f"{key}={value!r} leads out of the run directory (..): allowed a relative path inside it "
                          f"(e.g. tb)")


def _range(lo, hi) -> str:
    if hi is None:
        return f">= {lo}"
    if lo is None:
        return f"<= {hi}"
    return f"{lo}..{hi}"


def _inequality(key: str, lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    """A range as users write it: ``0 < eps <= 1``, ``success_radius > 0`` (the key's last name)."""
    name = key.rsplit(".", 1)[-1]
    left = f"{lo:g} {'<' if lo_open else '<='} " if lo is not None else ""
    right = f" {'<' if hi_open else '<='} {hi:g}" if hi is not None else ""
    if lo is not None and hi is None:  # one-sided: the name first
        return f"{name} {'>' if lo_open else '>='} {lo:g}"
    return f"{left}{name}{right}"
