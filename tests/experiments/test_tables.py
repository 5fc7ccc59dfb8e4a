"""Table aggregation reads sweep outputs only, and names missing jobs instead of averaging fewer."""

from __future__ import annotations

import pytest
import yaml

from advrl.experiments.tables import main
from tests.experiments.fake_jobs import write_result


def fake_sweep(root, combos, skip=(), broken=()):
    root.mkdir(parents=True)
    (root / "multirun.yaml").write_text(yaml.safe_dump(
        {"hydra": {"overrides": {"task": ["+experiment=straight", "attack.eps=0.1,0.9", "attack.T=15,25"]}}}))
    for i, (eps, T) in enumerate(combos):
        if (eps, T) in skip:
            continue
        d = root / str(i)
        (d / ".hydra").mkdir(parents=True)
        (d / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(["+experiment=straight", f"attack.eps={eps}",
                                                                     f"attack.T={T}"]))
        m = {"scenario": "straight", "seed": 2, "mode": "closed_loop", "eps": eps, "T": T, "attack_loss": 0.1,
             "runs": {"benign": {"target_distance": 50.0},
                      "random": {"actions_error": 0.01, "value_change_pct": -1.0, "target_distance": 49.0},
                      "attack": {"actions_error": 0.1 * eps, "value_change_pct": -20.0, "attack_loss": 0.05 * T,
                                 "target_distance": 10.0, "success": True}},
             "runs_composite": {"attack": {"target_distance": 10.0, "success": True}},
             "margin": {"succeeded": 3, "n": 14}}
        write_result(d, m)
        if (eps, T) in broken:  # truncated after its run finished
            (d / "metrics.json").write_text("{")


COMBOS = [(0.1, 15), (0.1, 25), (0.9, 15), (0.9, 25)]


def test_table3_from_a_complete_sweep(tmp_path, capsys):
    fake_sweep(tmp_path / "s", COMBOS)
    assert main(["table3", str(tmp_path / "s")]) == 0
    md = (tmp_path / "s" / "table3.md").read_text()
    assert "| straight | - | 0.9 | 25 | 1.2500 | 0.0900 | 0.0100 | 50.0 / 10.0 | 100% | 0.076 / 0.126 |" in md
    assert "| straight | - | 0.1 | 15 | 0.7500 | 0.0100 | 0.0100 | 50.0 / 10.0 | 100% | 0.091 / 0.064 |" in md
    assert (tmp_path / "s" / "table3.csv").read_text().count("\n") == 5
    assert main(["table2", str(tmp_path / "s")]) == 0
    t2 = (tmp_path / "s" / "table2.md").read_text()
    assert "| straight | - | closed_loop | frame | 1 |" in t2  # K = 1: no EOT; no held-out block in these runs
    assert "| 5.0 ± 4.0 (n=4) |" in t2  # attack / random actions error: 1, 1, 9, 9
    assert "50.0 ± 0.0 (n=4) / 49.0 ± 0.0 (n=4) / 10.0 ± 0.0 (n=4)" in t2


def test_missing_and_broken_jobs_are_named(tmp_path, capsys):
    fake_sweep(tmp_path / "s", COMBOS, skip=[(0.9, 25)], broken=[(0.1, 15)])
    assert main(["table3", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert "never started: attack.T=25, attack.eps=0.9" in err
    assert "edited or damaged" in err and "attack.eps=0.1" in err
    assert not (tmp_path / "s" / "table3.md").exists()
    assert main(["table3", str(tmp_path / "s"), "--allow-missing"]) == 0


@pytest.mark.parametrize("what", ["missing", "empty"])
def test_no_results_is_an_error(tmp_path, capsys, what):
    path = tmp_path / "nope"
    if what == "empty":
        path.mkdir()
    assert main(["table2", str(path)]) == 2
    assert str(path) in capsys.readouterr().err
