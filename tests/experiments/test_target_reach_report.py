"""`python -m advrl.experiments.target_reach`'s table and settings, on fabricated window records."""

from __future__ import annotations

import pytest

from advrl.experiments.target_reach import _where, base_overrides, main, table


def _rec(seed, reach, own, start=50, side=1):
    return {"seed": seed, "start": start, "side": side, "steer": -0.05, "in_view": 20, "T": 25, "reach": reach,
            "reachable": reach <= 3.0, "reach_policy_unseen": own, "reachable_policy_unseen": own <= 3.0}


def test_the_table_counts_reachable_windows_per_kind_and_the_windows_reachable_true_changes():
    right = [_rec(100, 0.0, 0.5), _rec(101, 4.0, 9.0), _rec(102, 2.0, 4.0), {"seed": 103, "infeasible": "no window"}]
    right[0]["reachable_window"], right[0]["changed"] = {"start": 50, "side": 1, "reach": 0.0}, False
    moved = {"start": 80, "side": 1, "reach": 1.0}
    right[1]["reachable_window"], right[1]["changed"] = moved, _where(right[1]) != _where(moved)
    right[2]["reachable_window"], right[2]["changed"] = right[0]["reachable_window"], False
    right[3]["reachable_window"], right[3]["changed"] = {"infeasible": "none"}, False
    text = table({"right": right}, reachable=True)
    assert text.splitlines()[-1] == "| right | 3 | 2/3 | 2.00 | 1/3 | 4.00 | 1/4 | 3 |"
    assert table({"right": right}, reachable=False).splitlines()[-1] == "| right | 3 | 2/3 | 2.00 | 1/3 | 4.00 |"


def test_the_paper_setting_is_the_paper_ppos_only():
    assert base_overrides("paper_ppo", True) == ["+experiment=paper"]
    assert base_overrides("a2c", False) == ["+experiment=benchmark", "policy=a2c"]
    with pytest.raises(SystemExit, match="--paper .* only with --policy paper_ppo, not a2c"):
        base_overrides("a2c", True)
    with pytest.raises(SystemExit):  # argparse: an unknown kind, one line on stderr
        main(["--kinds", "uphill"])
