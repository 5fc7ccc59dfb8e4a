"""A job that already finished in its run directory (same config, verified result) is not redone.

`advrl.run.execute` leaves ``finished.json`` (the result's sha256, the config digest) after a task
returns; started again in the same directory it logs ``already finished: <result>`` and returns
the stored result. No record, another config, or a truncated / changed / incomplete result: redone.
"""

from __future__ import annotations

import json
import logging
import os

import pytest

from advrl.config.schema import validate
from advrl.run import FINISHED, config_digest, execute

TINY_ROLLOUT = ["task=rollout", "rollout.episodes=1", "rollout.max_decisions=3", "seed=3"]


@pytest.fixture
def run(compose_cfg, tmp_path, caplog):
    """run(*overrides) -> (result, redone: bool) for the job in tmp_path/job."""
    caplog.set_level(logging.INFO, logger="advrl")
    job = tmp_path / "job"

    def _run(*extra):
        caplog.clear()
        out = execute(compose_cfg([*TINY_ROLLOUT, *extra]), job)
        skipped = f"already finished: {job / 'rollout.json'}" in caplog.text
        return out, not skipped

    _run.dir = job
    _run.log = caplog
    return _run


def _mtime(p):
    return os.stat(p).st_mtime_ns


def test_a_finished_job_is_returned_not_rerun(run):
    first, redone = run()
    assert redone
    result, rec = run.dir / "rollout.json", json.loads((run.dir / FINISHED).read_text())
    assert rec["file"] == "rollout.json" and rec["task"] == "rollout" and len(rec["sha256"]) == 64
    before = (_mtime(result), _mtime(run.dir / "run.json"), _mtime(run.dir / FINISHED))
    again, redone = run()
    assert not redone and again == first  # the stored result, the same numbers (timings included)
    assert (_mtime(result), _mtime(run.dir / "run.json"), _mtime(run.dir / FINISHED)) == before  # nothing written


def test_skip_finished_false_always_reruns(run):
    run()
    before = _mtime(run.dir / "rollout.json")
    _, redone = run("skip_finished=false")
    assert redone and _mtime(run.dir / "rollout.json") != before


def test_another_config_is_redone(run, compose_cfg):
    run()
    out, redone = run("rollout.max_decisions=4")
    assert redone and out["episodes"][0]["decisions"] == 4
    assert "was made by another config" in run.log.text
    rec = json.loads((run.dir / FINISHED).read_text())
    assert rec["config_sha256"] == config_digest(validate(compose_cfg([*TINY_ROLLOUT, "rollout.max_decisions=4"])))
    # and now that config is the finished one
    assert not run("rollout.max_decisions=4")[1]


@pytest.mark.parametrize("damage, words", [
    (lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]), "edited or damaged"),
    (lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "frames_per_s": 1.0})), "edited or damaged"),
    (lambda p: p.unlink(), "not found, though finished.json records it"),
], ids=["truncated", "changed", "deleted"])
def test_a_broken_result_is_redone(run, damage, words):
    first, _ = run()
    damage(run.dir / "rollout.json")
    out, redone = run()
    assert redone and words in run.log.text
    assert out["episodes"][0]["decisions"] == 3
    assert json.loads((run.dir / "rollout.json").read_text()) == out  # whole again


def test_no_record_or_a_broken_record_is_redone(run):
    run()
    (run.dir / FINISHED).unlink()  # e.g. killed after the result was written, before the record
    assert run()[1] and "no record of a finished run" in run.log.text
    (run.dir / FINISHED).write_text('{"file": "rollout.json", ')
    assert run()[1] and "finished.json: not valid JSON" in run.log.text


def test_a_result_without_the_required_keys_is_redone(run):
    """A record that matches but a result lacking the task's keys (e.g. written by other code)."""
    from advrl.io import atomic_write_json, sha256_file

    run()
    res = run.dir / "rollout.json"
    atomic_write_json(res, {"actor": "random"})
    rec = json.loads((run.dir / FINISHED).read_text())
    atomic_write_json(run.dir / FINISHED, {**rec, "sha256": sha256_file(res)})
    assert run()[1] and "lacks ['episodes']" in run.log.text


def test_a_started_run_clears_the_old_record(run, monkeypatch):
    """A redo that dies before it finishes leaves no record: the next run redoes it too."""
    import advrl.tasks.rollout as rollout

    run()
    monkeypatch.setattr(rollout, "run", lambda cfg, run_dir: (_ for _ in ()).throw(RuntimeError("killed")))
    with pytest.raises(RuntimeError):
        run("rollout.max_decisions=4")
    assert not (run.dir / FINISHED).exists()
