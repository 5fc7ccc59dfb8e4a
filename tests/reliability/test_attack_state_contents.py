"""A saved attack state whose digest checks out but whose contents a resumed run cannot continue
from (a patch of another shape than attack.patch_hw's, NaN in it, a damaged record) is refused in
one line naming the file, before "resuming" (it used to end in a traceback after it)."""

from __future__ import annotations

import pytest
import torch

from advrl.attack.optimise import AttackState
from advrl.attack.state import load_state, save_state
from advrl.io import ArtifactError

SHAPE = (1, 1, 25, 30)
SCHEDULE = {"restarts": [1, 0], "iterations": 10, "select_every": None}


def saved(path, **changes):
    """A state saved at iteration 3 (Adam's moments included), then `changes` written into its file."""
    patch = torch.zeros(SHAPE, requires_grad=True)
    opt = torch.optim.Adam([patch], lr=0.01)
    patch.sum().backward()
    opt.step()
    st = AttackState(iteration=3, patch=patch.detach(), best_patch=patch.detach().clone(), best_loss=0.5,
                     best_iteration=2, losses=[0.7, 0.6, 0.5], optimiser=opt.state_dict(),
                     candidate={"patch": patch.detach().clone(), "loss": 0.5, "iteration": 2})
    save_state(path, st, "digest", SCHEDULE)
    if changes:
        d = torch.load(path, weights_only=True)
        for key, change in changes.items():
            change(d) if callable(change) else d.__setitem__(key, change)
        torch.save(d, path)
    return path


def nan_at(key):
    def change(d):
        d[key][0, 0, 3, 4] = float("nan")
    return change


def moment(value):
    def change(d):
        d["optimiser"]["state"][0]["exp_avg"] = value
    return change


def candidate_without_patch(d):
    d["candidate"].pop("patch")


@pytest.mark.parametrize("changes, words", [
    ({"patch": nan_at("patch")}, "its patch holds non-finite values (nan or inf)"),
    ({"best_patch": nan_at("best_patch")}, "its best_patch holds non-finite values"),
    ({"patch": torch.zeros(1, 1, 20, 30)}, "its patch is (1, 1, 20, 30), not this run's (1, 1, 25, 30) (attack.patch_hw)"),
    ({"best_patch": torch.zeros(1, 25, 30)}, "its best_patch is (1, 25, 30), not this run's (1, 1, 25, 30)"),
    ({"moment": moment(torch.zeros(1, 1, 5, 6))}, "its optimiser's exp_avg is (1, 1, 5, 6), not this run's"),
    ({"moment": moment(torch.full(SHAPE, float("inf")))}, "its optimiser's exp_avg holds non-finite values"),
    ({"candidate": candidate_without_patch}, "its candidate record lacks patch"),
    ({"best_loss": float("nan")}, "its best loss is nan"),
    ({"checks": torch.zeros(2, 2, dtype=torch.float64)}, "its checks are (2, 2), not (n, 3)"),
])
def test_a_state_that_cannot_be_continued_is_one_line_naming_it(tmp_path, changes, words):
    path = saved(tmp_path / "attack_state.pt", **changes)
    with pytest.raises(ArtifactError) as e:
        load_state(path, "digest", SCHEDULE, "cpu", patch_shape=SHAPE)
    msg = str(e.value)
    assert msg.startswith(f"{path}: not a usable attack state: ") and words in msg, msg
    assert msg.endswith("; delete it to start afresh") and "\n" not in msg


def test_a_sound_state_resumes_and_another_digest_still_starts_afresh(tmp_path):
    path = saved(tmp_path / "attack_state.pt")
    st = load_state(path, "digest", SCHEDULE, "cpu", patch_shape=SHAPE)
    assert st.iteration == 3 and tuple(st.patch.shape) == SHAPE
    bad = saved(tmp_path / "other.pt", patch=torch.zeros(1, 1, 20, 30))
    assert load_state(bad, "another digest", SCHEDULE, "cpu", patch_shape=SHAPE) is None  # not this run's: unused


def test_the_attack_task_refuses_a_nan_patch_before_resuming(tmp_path, caplog):
    """task=attack passes attack.patch_hw's shape: a state saved with this run's digest and
    schedule but a NaN in its patch is one line, and the run does not resume it."""
    import logging

    from advrl.attack.patch_attack import PhysicalPatchAttack
    from advrl.attack.state import STATE_FILE
    from advrl.config.schema import validate
    from advrl.run import error_line, execute
    from tests.reliability.test_attack_digests import attack_cfg, save_tiny_world

    world, cache, run_dir = save_tiny_world(tmp_path / "wm"), tmp_path / "cache", tmp_path / "run"
    cfg = attack_cfg(world, cache, iterations=4)
    state = run_dir / STATE_FILE
    run_dir.mkdir()
    with PhysicalPatchAttack(validate(cfg)) as attack:
        st = attack.fresh_state()
        assert tuple(st.patch.shape) == (1, 1, *validate(cfg).attack.patch_hw)
        st.iteration, st.patch[0, 0, 0, 0] = 2, float("nan")
        save_state(state, st, attack.state_digest, attack.plan.schedule)
    caplog.set_level(logging.INFO)
    with pytest.raises(ArtifactError) as e:
        execute(cfg, run_dir)
    assert error_line(e.value) == (f"advrl: error: {state}: not a usable attack state: its patch holds non-finite "
                                   f"values (nan or inf); delete it to start afresh")
    assert "resuming the attack" not in caplog.text
