"""Errors of the attack that end a run in one line (advrl/run.py maps them), importable without
importing the attack (torch, the simulators)."""

from __future__ import annotations


class WorkerError(RuntimeError):
    """A simulator worker (`advrl.attack.eot_workers`) failed (its own error's line), or died."""
