"""The kill-and-resume check of an ensemble attack whose second member is the search (or, with
EOT, the imagination), shared by the ensemble's tests (tests/attack/test_ensemble.py at K = 1,
test_ensemble_eot.py at K = 2)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from advrl.attack.ensemble import ensemble_saver, load_ensemble_state


class Killed(Exception):
    """The stand-in for the process dying right after a member saved its state."""


def kill_in_the_search_and_resume(attack, run_dir: Path, killed_at: int = 2):
    """`attack` (attack.mode=ensemble, attack.ensemble=[closed_loop, search] or [closed_loop,
    imagination], attack.save_every=1, a first member of 2 iterations) run saving into `run_dir`
    (`ensemble_saver`) and killed right after the second member saved its step `killed_at`; the
    states saved there (`load_ensemble_state`) are the second member's, after the first member's
    finished one; the attack
    resumed from them. Returns the resumed `AttackResult`."""

    save = ensemble_saver(run_dir, attack)

    def save_and_die(state) -> None:
        save(state)
        if state.running == 1 and state.states[1].iteration == killed_at:
            raise Killed

    with pytest.raises(Killed):
        attack.generate(save=save_and_die, progress=False)
    state = load_ensemble_state(run_dir, attack)
    assert state.running == 1 and [s.iteration for s in state.states] == [2, killed_at]
    return attack.generate(state, progress=False)


def assert_the_uninterrupted_run(resumed, full) -> None:
    """The resumed run's result is the uninterrupted run's: the same winning member and patch,
    each member's checks and losses the same."""
    assert resumed.ensemble.won == full.ensemble.won and torch.equal(resumed.patch, full.patch)
    for a, b in zip(resumed.ensemble.members, full.ensemble.members, strict=True):
        assert a.state.checks == b.state.checks and a.state.losses == b.state.losses
