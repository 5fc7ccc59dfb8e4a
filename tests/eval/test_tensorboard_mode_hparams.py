"""A search's and an ensemble's TensorBoard hparams hold their own settings: the query budget,
the search's method and population, the ensemble's members (as text); a run's hparams hold no
setting of a method it does not run."""

from __future__ import annotations

import pytest

from tests.eval.test_tensorboard_sweep import read_hparams_of


@pytest.mark.parametrize("overrides, expected", [
    (["attack.mode=search", "attack.queries=640", "attack.search.method=nes", "attack.search.population=16"],
     {"attack.mode": "search", "attack.queries": 640, "attack.search.method": "nes", "attack.search.population": 16}),
    (["attack.mode=ensemble", "attack.ensemble=[search,closed_loop]", "attack.queries=96",
      "attack.search.population=12"],
     {"attack.mode": "ensemble", "attack.queries": 96, "attack.search.method": "square",
      "attack.search.population": 12, "attack.ensemble": "['search', 'closed_loop']"}),
])
def test_the_search_and_ensemble_settings_are_in_the_hparams(typed_cfg, tmp_path, overrides, expected):
    hp = read_hparams_of(typed_cfg(["task=attack", *overrides]), tmp_path)
    assert {k: hp.get(k) for k in expected} == expected


# the settings only some methods read, by their key (a group: any key under it)
MODE_SETTINGS = ("attack.queries", "attack.search", "attack.ensemble", "attack.ensemble_warm_start",
                 "attack.ensemble_iterations", "attack.imagination", "attack.view")


@pytest.mark.parametrize("overrides, present", [
    ([], ()),
    (["attack.mode=search"], ("attack.queries", "attack.search")),
    (["attack.mode=imagination"], ("attack.imagination", "attack.view")),
    (["attack.mode=imagination", "attack.imagination=vae"], ("attack.imagination",)),  # no renderer, no ground map
    (["attack.mode=digital"], ()),
    (["attack.mode=ensemble", "attack.ensemble=[closed_loop,search]"],
     ("attack.queries", "attack.search", "attack.ensemble", "attack.ensemble_warm_start", "attack.ensemble_iterations")),
    (["attack.mode=ensemble", "attack.ensemble=[closed_loop,imagination]"],
     ("attack.ensemble", "attack.ensemble_warm_start", "attack.ensemble_iterations", "attack.imagination",
      "attack.view")),
])
def test_the_hparams_hold_only_the_settings_the_runs_methods_read(typed_cfg, overrides, present):
    from advrl.eval.tensorboard import attack_hparams
    from tests.eval.test_tensorboard_sweep import attack_metrics_json

    hp, _ = attack_hparams(typed_cfg(["task=attack", *overrides]), attack_metrics_json(robust=False))
    held = {s for s in MODE_SETTINGS if any(k == s or k.startswith(s + ".") for k in hp)}
    assert held == set(present)
    # the settings every method reads stay
    assert {"attack.mode", "attack.eps", "attack.iterations", "attack.patch_hw", "attack.view_gradient"} <= set(hp)
