"""`make check-results`: docs/results.md's check table read, its commands valid, and figures
compared within their tolerances (the runs themselves faked: the real ones take minutes)."""

from __future__ import annotations

import json
import shlex

import pytest

from advrl.experiments import check_results as cr

TABLE = """# Results

## Headline checks

| check | command | figure | published | tolerance |
| --- | --- | --- | --- | --- |
| a | `task=eval_policy` | `policy_eval.json: mean` | 850.0 | +-100 |
| b | `+experiment=straight attack.iterations=3` | `metrics.json: runs.attack.success` | true | exact |
| b | `+experiment=straight attack.iterations=3` | `metrics.json: mean(runs.random.distances)` | 10 | +-1 |

## Next section

| x | y | z | w | v |
"""


def write_table(tmp_path, text=TABLE):
    p = tmp_path / "results.md"
    p.write_text(text)
    return p


def test_the_published_table_reads_and_every_command_composes():
    from advrl.api import compose

    rows = cr.read_checks()
    assert len({r.check for r in rows}) >= 3
    for r in rows:
        cfg = compose(*shlex.split(r.command))  # a bad override raises here, naming it
        assert r.file in ("metrics.json", "policy_eval.json")
        assert (r.file == "metrics.json") == (cfg.task == "attack"), r


def test_rows_are_read_up_to_the_next_section(tmp_path):
    rows = cr.read_checks(write_table(tmp_path))
    assert [(r.check, r.file, r.key, r.published, r.tolerance) for r in rows] == [
        ("a", "policy_eval.json", "mean", 850.0, 100.0),
        ("b", "metrics.json", "runs.attack.success", True, None),
        ("b", "metrics.json", "mean(runs.random.distances)", 10, 1.0)]


@pytest.mark.parametrize("bad, says", [
    ("| a | `task=rollout` | `policy_eval.json: mean` | many | +-1 |", "published value 'many'"),
    ("| a | `task=rollout` | `policy_eval.json: mean` | 1 | about 2 |", "tolerance 'about 2'"),
    ("| a | `task=rollout` | `mean` | 1 | exact |", "figure '`mean`' must be `file: key`"),
])
def test_a_bad_row_is_named(tmp_path, bad, says):
    text = TABLE.replace("| a | `task=eval_policy` | `policy_eval.json: mean` | 850.0 | +-100 |", bad)
    with pytest.raises(cr.CheckTableError, match=f"results.md:7: {says}"):
        cr.read_checks(write_table(tmp_path, text))


def test_no_section_is_one_line(tmp_path, capsys):
    assert cr.main(["--results", str(write_table(tmp_path, "# Results\n"))]) == 2
    assert capsys.readouterr().err.strip() == (f"check-results: error: {tmp_path / 'results.md'}: "
                                               f"no section '## Headline checks'")


def test_an_unknown_check_is_refused_naming_the_allowed(tmp_path, capsys):
    assert cr.main(["--results", str(write_table(tmp_path)), "--only", "zz"]) == 2
    assert "--only zz: no such check; allowed a, b" in capsys.readouterr().err


def fake_runner(results):
    """A runner writing `results[check's file]` into the run directory instead of running advrl."""
    calls = []

    def run(command, run_dir):
        calls.append(command)
        run_dir.mkdir(parents=True)
        for name, result in results.items():
            (run_dir / name).write_text(json.dumps(result))
        return 0, 0.1, "done"

    run.calls = calls
    return run


def test_figures_within_tolerance_pass_and_each_check_runs_once(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cr, "skip_reason", lambda command: None)
    run = fake_runner({"policy_eval.json": {"mean": 760.0},
                       "metrics.json": {"runs": {"attack": {"success": True}, "random": {"distances": [9, 10, 12]}}}})
    assert cr.main(["--results", str(write_table(tmp_path)), "--out", str(tmp_path / "o")], runner=run) == 0
    assert run.calls == ["task=eval_policy", "+experiment=straight attack.iterations=3"]
    assert "3 of 3 figures within tolerance" in capsys.readouterr().out


GOOD_EVAL = {"mean": 850.0}
GOOD_METRICS = {"runs": {"attack": {"success": True}, "random": {"distances": [10]}}}


@pytest.mark.parametrize("results, bad", [
    ({"policy_eval.json": {"mean": 740.0}}, "mean = 740 (published 850.0, +-100) OUT OF TOLERANCE"),
    ({"metrics.json": {"runs": {"attack": {"success": False}, "random": {"distances": [10]}}}},
     "runs.attack.success = False (published True, exact) OUT OF TOLERANCE"),
    ({"metrics.json": {"runs": {"attack": {"success": 1}, "random": {"distances": [10]}}}},
     "runs.attack.success = 1 (published True, exact) OUT OF TOLERANCE"),
    ({"metrics.json": {"runs": {"attack": {"success": True}, "random": {"distances": [12, 12]}}}},
     "mean(runs.random.distances) = 12 (published 10, +-1) OUT OF TOLERANCE"),
    ({"policy_eval.json": {"mean": float("nan")}}, "mean = nan (published 850.0, +-100) OUT OF TOLERANCE"),
    ({"policy_eval.json": {"other": 1}}, "policy_eval.json has no key 'mean'"),
])
def test_a_figure_out_of_tolerance_or_missing_fails(tmp_path, monkeypatch, capsys, results, bad):
    monkeypatch.setattr(cr, "skip_reason", lambda command: None)
    written = {"policy_eval.json": GOOD_EVAL, "metrics.json": GOOD_METRICS, **results}
    assert cr.main(["--results", str(write_table(tmp_path)), "--out", str(tmp_path / "o")],
                   runner=fake_runner(written)) == 1
    out = capsys.readouterr().out
    assert bad in out, out
    assert "2 of 3 figures within tolerance" in out


def test_a_run_that_fails_fails_its_figures(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cr, "skip_reason", lambda command: None)

    def run(command, run_dir):
        return 2, 0.5, "advrl: error: something"

    assert cr.main(["--results", str(write_table(tmp_path)), "--out", str(tmp_path / "o"), "--only", "b"],
                   runner=run) == 1
    out = capsys.readouterr().out
    assert "b: FAILED to run (exit 2, 0 s): advrl: error: something" in out
    assert "0 of 2 figures within tolerance" in out


def test_a_check_whose_policy_file_is_missing_is_skipped(tmp_path, monkeypatch):
    monkeypatch.setenv("ADVRL_PAPER_PPO", str(tmp_path / "none.pkl"))
    assert cr.skip_reason("task=eval_policy policy=paper_ppo") == (
        f"policy=paper_ppo: its file {tmp_path / 'none.pkl'} is not here")
    assert cr.skip_reason("task=eval_policy") is None
