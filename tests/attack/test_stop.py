"""attack.stop: the attack ends after N physical checks in a row succeeded with a margin, or after P
iterations without a new best loss; off by default (the paper's I iterations, the same numbers and
digests as before it existed); range-checked; a resumed run stops where the uninterrupted one does;
the first success and the stop are in metrics.json's timing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from advrl.attack.optimise import AttackState, EarlyStop, LossProblem, Selection, optimise_patch
from advrl.attack.problem import IterationRecord
from advrl.attack.state import load_state, save_state
from advrl.config.schema import ConfigError
from tests.attack.test_optimise import make_problem, problem_parts  # noqa: F401  (the fixture)

SCHEDULE = {"restarts": [1, 0], "iterations": 60, "select_every": 3}


def bowl(p, patch):
    loss = ((patch - 0.3) ** 2).sum()
    return loss, IterationRecord(float(loss.detach()), np.zeros((p.T, 3)))


def distance_judge(calls=None):
    """The 'world': the car ends |mean - 0.3| * 20 world units from the target (success within 3)."""

    def judge(patch):
        d = abs(float(patch.mean()) - 0.3) * 20
        if calls is not None:
            calls.append(d)
        return d * d, d <= 3.0, d

    return judge


def fresh(value=-0.5):
    p0 = torch.full((1, 1, 5, 6), value)
    return AttackState(iteration=0, patch=p0.clone(), best_patch=p0.clone(), best_loss=float("inf"),
                       best_iteration=-1)


@pytest.fixture
def p(problem_parts):  # noqa: F811
    return LossProblem(make_problem(problem_parts), bowl, "bowl")


def test_after_success_stops_once_n_checks_in_a_row_were_within_the_margin(p):
    calls = []
    sel = Selection(3, distance_judge(calls))
    stop = EarlyStop(after_success=2, within=3.0 * 0.5)
    run, _ = optimise_patch(p, 60, 0.02, fresh(), progress=False, selection=sel, stop=stop)
    d = run.check_distances
    assert run.stopped == "after_success" and run.iteration < 60
    assert len(d) == len(run.checks) == len(calls) and d == pytest.approx(calls)
    assert d[-1] <= 1.5 and d[-2] <= 1.5 and not (len(d) > 2 and d[-3] <= 1.5)  # the first two in a row
    assert run.iteration == 3 * len(d), "it stops at the check that made the streak"
    # a success without the margin does not count: some check succeeded (<= 3) before the streak
    assert any(1.5 < x <= 3.0 for x in d)
    first = next(i for i, c in enumerate(run.checks) if c[2])
    assert run.first_success["iteration"] == run.checks[first][0] and run.first_success["seconds"] > 0
    assert run.chosen["success"]  # the patch returned is a judged success
    # off: the same iterations as the plain loop, to the end
    plain, _ = optimise_patch(p, 60, 0.02, fresh(), progress=False, selection=sel)
    assert plain.stopped is None and plain.iteration == 60
    assert plain.losses[:run.iteration] == run.losses and plain.checks[:len(run.checks)] == run.checks


def test_patience_stops_after_p_iterations_without_a_new_best_and_judges_the_pending_patch(p):
    seq = [5.0, 4.0, 3.0, 3.5, 3.6, 3.7, 3.8, 2.0, 1.0]

    def scripted(p, patch):  # the losses of a run that stalls after iteration 2
        it = len(seen)
        seen.append(patch.clone())
        loss = (patch * 0).sum() + seq[it]
        return loss, IterationRecord(seq[it], np.zeros((p.T, 3)))

    seen = []
    judged = []
    sel = Selection(10, lambda patch: (judged.append(patch.clone()) or 1.0, False, 9.0))
    run, _ = optimise_patch(LossProblem(p.base, scripted, "scripted"), 9, 0.02, fresh(), progress=False, selection=sel,
                            stop=EarlyStop(patience=3))
    assert run.stopped == "patience" and run.iteration == 6 and run.best_iteration == 2  # 5 - 2 = 3
    # the period's candidate (the best since the last check) is judged at the stop, as at the end
    assert [c[0] for c in run.checks] == [2] and torch.equal(judged[0], seen[2])
    assert run.returned_patch()[1] == 2 and run.first_success is None


def test_a_resumed_run_stops_where_the_uninterrupted_one_does(p, tmp_path):
    sel = Selection(3, distance_judge())
    stop = EarlyStop(after_success=2, within=1.5, patience=50)
    full, _ = optimise_patch(p, 60, 0.02, fresh(), progress=False, selection=sel, stop=stop)
    assert full.stopped == "after_success"

    class Killed(Exception):
        pass

    def save_and_die(st):
        save_state(tmp_path / "s.pt", st, "d", SCHEDULE)
        raise Killed

    with pytest.raises(Killed):  # killed mid-run, a candidate pending
        optimise_patch(p, 60, 0.02, fresh(), progress=False, selection=sel, stop=stop, save=save_and_die,
                       save_every=4)
    half = load_state(tmp_path / "s.pt", "d", SCHEDULE, "cpu")
    assert 0 < half.iteration < full.iteration and half.seconds > 0
    resumed, _ = optimise_patch(p, 60, 0.02, half, progress=False, selection=sel, stop=stop)
    assert resumed.stopped == full.stopped and resumed.iteration == full.iteration
    assert resumed.losses == full.losses and resumed.checks == full.checks
    assert resumed.check_distances == full.check_distances
    assert resumed.first_success["iteration"] == full.first_success["iteration"]
    assert torch.equal(resumed.returned_patch()[0], full.returned_patch()[0])
    # the state saved where it stopped stops again at once: no iteration more, the same patch
    saved = []
    optimise_patch(p, 60, 0.02, fresh(), progress=False, selection=sel, stop=stop,
                   save=lambda st: save_state(tmp_path / "end.pt", st, "d", SCHEDULE) or saved.append(st.iteration))
    assert saved[-1] == full.iteration, "the state is saved at the stop"
    end = load_state(tmp_path / "end.pt", "d", SCHEDULE, "cpu")
    again, _ = optimise_patch(p, 60, 0.02, end, progress=False, selection=sel, stop=stop)
    assert again.stopped == "after_success" and again.iteration == full.iteration
    assert len(again.losses) == len(full.losses)
    assert torch.equal(again.returned_patch()[0], full.returned_patch()[0])
    # a state saved before distances were recorded loads with none known
    d = torch.load(tmp_path / "end.pt", weights_only=True)
    for key in ("check_distances", "seconds", "first_success"):
        d.pop(key)
    torch.save(d, tmp_path / "old.pt")
    old = load_state(tmp_path / "old.pt", "d", SCHEDULE, "cpu")
    assert len(old.check_distances) == len(old.checks) and all(np.isnan(old.check_distances))


def test_stop_is_range_checked_with_one_line_naming_the_key(typed_cfg):
    cfg = typed_cfg(["+experiment=straight"])
    s = cfg.attack.stop
    assert s.after_success is None and s.patience is None and not s.on  # off: the paper's I iterations
    for override, words in [("attack.stop.after_success=0", ["attack.stop.after_success=0", ">= 1"]),
                            ("attack.stop.patience=-2", ["attack.stop.patience=-2", ">= 1"]),
                            ("attack.stop.margin=0", ["attack.stop.margin=0", "0 < margin <= 1"]),
                            ("attack.stop.margin=1.5", ["attack.stop.margin=1.5", "0 < margin <= 1"]),
                            ("attack.stop.after_success=2 attack.select=loss",
                             ["attack.stop.after_success=2", "attack.select=physical"]),
                            ("attack.stop.after_success=2 attack.mode=imagination",
                             ["attack.stop.after_success=2", "attack.select=physical"])]:
        with pytest.raises(ConfigError) as e:
            typed_cfg(["+experiment=straight", *override.split()])
        line = str(e.value)
        assert "\n" not in line
        for w in words:
            assert w in line, (w, line)
    with pytest.raises(Exception, match="attack.stop.patience"):  # Hydra's type check, at composition
        typed_cfg(["+experiment=straight", "attack.stop.patience=abc"])
    on = typed_cfg(["+experiment=straight", "attack.stop.after_success=3", "attack.stop.patience=100"]).attack.stop
    assert on.on and on.after_success == 3 and on.margin == 0.8
    with pytest.raises(ValueError, match="after_success"):
        EarlyStop(after_success=0)


def test_stop_off_keeps_the_digests_of_runs_made_before_it(typed_cfg):
    """Off, attack.stop is left out of the config's digest: finished runs and saved attack states
    made before it existed keep theirs; on, it is part of the job."""
    from advrl.io.digest import config_digest

    off = typed_cfg(["+experiment=straight"]).as_dict()
    before = {**off, "attack": {k: v for k, v in off["attack"].items() if k != "stop"}}
    assert config_digest(off) == config_digest(before)
    margin = typed_cfg(["+experiment=straight", "attack.stop.margin=0.5"]).as_dict()  # off: the margin is unused
    assert config_digest(margin) == config_digest(before)
    on = typed_cfg(["+experiment=straight", "attack.stop.patience=10"]).as_dict()
    assert config_digest(on) != config_digest(before)


def test_the_task_stops_and_records_the_stop_and_first_success(p, monkeypatch):
    """PhysicalPatchAttack.generate and metrics: attack.stop becomes the optimiser's EarlyStop (the
    margin times eval.success_radius), and timing holds the stop and the first success."""
    import advrl
    from advrl.attack.patch_attack import AttackResult, PhysicalPatchAttack, early_stop

    cfg = advrl.compose("+experiment=straight", "attack.stop.after_success=2", "attack.stop.margin=0.5",
                        "eval.success_radius=4")
    stop = early_stop(cfg)
    assert stop.after_success == 2 and stop.within == pytest.approx(2.0) and stop.patience is None
    assert early_stop(advrl.compose("+experiment=straight")) is None
    sel = Selection(3, distance_judge())
    st, secs = optimise_patch(p, 60, 0.02, fresh(), progress=False, selection=sel, stop=stop)
    captured = {}
    monkeypatch.setattr("advrl.attack.patch_attack.attack_metrics",
                        lambda *a: captured.setdefault("timing", a[-1]))
    attack = PhysicalPatchAttack.__new__(PhysicalPatchAttack)
    attack.setup, attack.plan, attack.inputs, attack.digest, attack.cfg = None, None, {}, "d", cfg
    timing = attack.metrics(AttackResult(*st.returned_patch(), st, secs, st.iteration), None)
    assert timing["stopped_by"] == "after_success" and timing["stopped_at"] == st.iteration
    assert timing["iterations_run"] == st.iteration
    assert timing["first_success_iteration"] == st.first_success["iteration"]
    assert 0 < timing["first_success_s"] <= st.seconds
