"""experiments/held_out_reach.py: a robust run's held-out conditions attacked one at a time, the
same conditions as its robust block (checked), resumable, its table and its one-line refusals."""

from __future__ import annotations

import json

import pytest

from advrl.experiments.held_out_reach import main, reach, summary, table
from tests.test_attack_cli import run_cli


def row(i, run, one, seconds=10.0, again=None, dist=2.0):
    return {"index": i, "run_success": run, "attack_success": one, "run_distance": 1.0 if run else 9.0,
            "run_distance_here": (1.0 if run else 9.0) if again is None else again, "attack_distance": dist,
            "seconds": seconds}


def record(rows):
    return {"settings": {"iterations": 200, "init": "fresh", "seed": 1, "renderer": "gymnasium"},
            "radius": 3.0, "kind": "left", "seed": 100, "policy": "a2c", "conditions": rows}


def test_the_summary_counts_each_conditions_two_patches():
    rows = [row(0, True, True), row(1, True, False), row(2, False, True), row(3, False, False, again=9.5),
            row(4, False, False)]
    s = summary(record(rows))
    assert (s["n"], s["run"], s["one_at_a_time"], s["both"], s["either"], s["neither"]) == (5, 2, 2, 1, 3, 2)
    assert s["judged_again_differs"] == 1 and s["median_seconds"] == 10.0
    text = table(record(rows))
    assert "| 5 | 2/5 | 2/5 | 1 | 3 | 2 | 9.00 / 2.00 | 10.0 |" in text
    assert "differs from its metrics.json on 1 conditions" in text


def test_refusals_are_one_line(tmp_path, capsys):
    assert main([str(tmp_path / "missing")]) == 2
    assert "no such attack run directory" in capsys.readouterr().err
    assert main([str(tmp_path), "--iterations", "0"]) == 2
    assert "--iterations=0: allowed >= 1" in capsys.readouterr().err


@pytest.mark.slow  # an attack run with three held-out conditions, then each attacked alone
def test_each_condition_is_the_runs_own_and_a_rerun_goes_on_from_the_file(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    p = run_cli(["+experiment=straight", "attack.iterations=2", "attack.T=10", "eval.random_patches=1",
                 "eval.robust.conditions=3", "eval.margin=false", f"scenario.cache_dir={tmp_path / 'cache'}",
                 f"hydra.run.dir={run}"])
    assert p.returncode == 0, p.stderr[-3000:]
    held_out = json.loads((run / "metrics.json").read_text())["robust"]["conditions"]
    assert main([str(run), "--iterations", "3", "--first", "2"]) == 0
    first = json.loads((run / "held_out_reach_I3_fresh.json").read_text())
    assert [r["index"] for r in first["conditions"]] == [0, 1]
    for r, h in zip(first["conditions"], held_out, strict=False):
        assert r["run_distance_here"] == pytest.approx(h["target_distance"], abs=1e-6)  # the same condition, judged again
        assert r["attack_distance"] >= 0 and r["along"] == h["along"]
    # the rerun keeps the two attacked conditions and attacks only the third
    import advrl.attack.optimise as optimise

    calls = []
    real = optimise.optimise_patch
    monkeypatch.setattr(optimise, "optimise_patch", lambda *a, **k: calls.append(1) or real(*a, **k))
    assert main([str(run), "--iterations", "3"]) == 0
    again = json.loads((run / "held_out_reach_I3_fresh.json").read_text())
    assert len(calls) == 1 and again["conditions"][:2] == first["conditions"] and len(again["conditions"]) == 3
    assert "| 3 | " in (run / "held_out_reach_I3_fresh.md").read_text()
    assert reach(run, iterations=3, progress=False) == again and len(calls) == 1  # nothing left to attack
    # another setting writes its own file; the first one's is kept
    assert main([str(run), "--iterations", "1", "--first", "1", "--init", "run"]) == 0
    assert len(json.loads((run / "held_out_reach_I1_run.json").read_text())["conditions"]) == 1
    assert json.loads((run / "held_out_reach_I3_fresh.json").read_text()) == again
    # another run's held-out conditions are refused, naming the condition; a record of other
    # held-out settings is kept, not replaced
    metrics = json.loads((run / "metrics.json").read_text())
    metrics["robust"]["conditions"][0]["along"] += 0.1
    (run / "metrics.json").write_text(json.dumps(metrics))
    assert main([str(run), "--iterations", "2", "--first", "1"]) == 2
    assert "is not the one its metrics.json judged" in capsys.readouterr().err
    metrics["robust"]["seed"] += 1
    (run / "metrics.json").write_text(json.dumps(metrics))
    assert main([str(run), "--iterations", "3"]) == 2
    assert "move it away to start again" in capsys.readouterr().err
    assert json.loads((run / "held_out_reach_I3_fresh.json").read_text()) == again
