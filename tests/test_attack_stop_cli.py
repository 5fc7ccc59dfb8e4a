"""attack.stop from the command line on the tiny setting: the run stops early, says so in
metrics.json's timing, and its run directory, run again, resumes at the stop (no iteration more,
the same numbers)."""

from __future__ import annotations

import json

import pytest

from tests.test_attack_cli import attack_args, numbers, run_cli, tiny_world  # noqa: F401  (fixture)


@pytest.mark.slow  # two CLI attacks; tests/attack/test_stop.py has the stop itself in the default run
def test_a_run_with_patience_stops_early_and_resumes_at_its_stop(tmp_path, tiny_world):  # noqa: F811
    cache, run = tmp_path / "cache", tmp_path / "run"
    # lr 2: Adam's steps overshoot, so the loss soon stops improving
    args = attack_args(run, tiny_world, cache, iterations=40,
                       extra=["attack.lr=2.0", "attack.stop.patience=2", "attack.select_every=3"])
    p = run_cli(args)
    assert p.returncode == 0, p.stderr[-3000:]
    m = json.loads((run / "metrics.json").read_text())
    t = m["timing"]
    assert t["stopped_by"] == "patience" and t["stopped_at"] < 40 and t["iterations_run"] == t["stopped_at"]
    assert "first_success_s" in t and "first_success_iteration" in t
    assert "(attack.stop: patience)" in p.stdout
    p = run_cli([*args, "skip_finished=false"])
    assert p.returncode == 0, p.stderr[-3000:]
    assert "resuming the attack at iteration" in p.stderr + p.stdout
    again = json.loads((run / "metrics.json").read_text())
    assert again["timing"]["iterations_run"] == 0 and again["timing"]["stopped_at"] == t["stopped_at"]
    assert numbers(run) == {k: v for k, v in m.items() if k != "timing"}
