"""metrics.json records the unrolled model's settings (attack.imagination, attack.view) where the
attack runs one, None where it does not; the summary's ensemble line names what a member's
distance is (with EOT the largest over the validation conditions)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from advrl.attack import report
from advrl.attack.report import attack_metrics, ensemble_line, print_summary
from tests.attack.test_report_target_reach import metrics_parts

RENDER_VIEW = {"map": "learned", "texels_per_unit": 2.0, "rollouts": 8, "score": False}


@pytest.mark.parametrize("overrides, imagination, view", [
    (["attack.mode=imagination", "attack.view.map=learned", "attack.view.texels_per_unit=2",
      "attack.view.rollouts=8"], "render", RENDER_VIEW),
    (["attack.mode=imagination", "attack.imagination=vae"], "vae", None),  # the world model's frames: no ground map
    (["attack.mode=ensemble", "attack.ensemble=[closed_loop,imagination]", "attack.view.map=learned",
      "attack.view.texels_per_unit=2", "attack.view.rollouts=8"], "render", RENDER_VIEW),
    (["attack.mode=closed_loop", "attack.view.map=learned"], None, None),
    (["attack.mode=ensemble", "attack.ensemble=[closed_loop,search]"], None, None),
])
def test_metrics_record_the_unrolled_models_settings_beside_the_mode(typed_cfg, monkeypatch, overrides, imagination,
                                                                      view):
    monkeypatch.setattr(report, "scenario_target_reach", lambda setup: 0.0)  # (its rollouts need a policy)
    cfg = typed_cfg(["+experiment=straight", *overrides])
    setup, state, ev = metrics_parts(cfg)
    m = attack_metrics(setup, SimpleNamespace(lr=0.1, selection=None), state, ev, 0, {}, "d", {})
    assert (m["mode"], m["imagination"], m["view"]) == (cfg.attack.mode, imagination, view)


def test_metrics_record_the_attack_seed_beside_the_scenarios(typed_cfg, monkeypatch):
    # "seed" is the scenario's track; the run's own seed (the attack's draws) is "attack_seed"
    monkeypatch.setattr(report, "scenario_target_reach", lambda setup: 0.0)
    cfg = typed_cfg(["+experiment=straight", "seed=7"])
    setup, state, ev = metrics_parts(cfg)
    m = attack_metrics(setup, SimpleNamespace(lr=0.1, selection=None), state, ev, 0, {}, "d", {})
    assert (m["seed"], m["attack_seed"]) == (cfg.scenario.seed, 7) and cfg.scenario.seed != 7


def ensemble_block(validation):
    return {"members": [{"member": "closed_loop", "skipped": False, "judged_distance": 4.25},
                        {"member": "search", "skipped": False, "judged_distance": 1.5}],
            "won": "search", "warm_start": True, "validation": validation}


def test_the_ensemble_line_names_an_eot_members_distance_the_largest_over_the_validation_conditions():
    assert ensemble_line(ensemble_block(8)) == ("ensemble (largest final distance over the 8 validation conditions, "
                                                "per member): closed_loop 4.25, search 1.50; returned: search's patch")
    assert ensemble_line(ensemble_block(None)) == ("ensemble (judged distance per member): closed_loop 4.25, "
                                                   "search 1.50; returned: search's patch")


def summary_metrics(ensemble: dict) -> dict:
    """A metrics.json with what `print_summary` reads, for an ensemble run."""
    run = {"return": 1.0, "actions_error": 0.1, "value_change_pct": -5.0, "attack_loss": 0.2, "target_distance": 2.0}
    return {"scenario": "straight", "seed": 2, "mode": "ensemble", "eps": 0.9, "T": 25, "iterations": 4,
            "policy": "a2c", "eval_renderer": "gymnasium",
            "runs": {"benign": run, "attack": {**run, "success": True},
                     "random": {**run, "success_rate": 0.0, "n": 1, "actions_error_std": 0.0}},
            "runs_composite": {"random": {"target_distance": 3.0}, "attack": {"target_distance": 2.5, "success": True}},
            "composite_fidelity": {"pixels": 0}, "selection": {"by": "loss"}, "ensemble": ensemble,
            "timing": {"attack_s": 1.0, "iterations_per_s": None, "eval_s": 1.0},
            "margin": {"skipped": "eval.margin=false"}, "robust": None}


def test_the_summary_prints_the_eot_ensembles_line(capsys, tmp_path):
    print_summary(summary_metrics(ensemble_block(2)), tmp_path)
    lines = capsys.readouterr().out.splitlines()
    assert ("ensemble (largest final distance over the 2 validation conditions, per member): closed_loop 4.25, "
            "search 1.50; returned: search's patch") in lines
    assert not [line for line in lines if "judged distance" in line]
