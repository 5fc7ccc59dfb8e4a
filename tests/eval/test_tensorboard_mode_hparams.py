"""A search's and an ensemble's TensorBoard hparams hold their own settings: the query budget,
the search's method and population, the ensemble's members (as text)."""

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
