"""The sweep and table readers trust nothing: a result must be the file its finished.json names,
a JSON object with every key they read, each number finite; a job twice is refused; every
malformed file ends in one line naming it (exit 2), never a traceback or a silent aggregate."""

from __future__ import annotations

import json
import shutil

import pytest
import yaml

from advrl.experiments import benchmark, fig3, tables
from tests.experiments.fake_jobs import write_result
from tests.experiments.test_figures import fake_sweep as fake_fig3_sweep
from tests.experiments.test_tables import COMBOS, fake_sweep


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("experiments: error: "), err
    return lines[0]


def table3(sweep) -> int:
    return tables.main(["table3", str(sweep)])


def _metrics(sweep, job=0):
    return sweep / str(job) / "metrics.json"


def test_a_hand_edited_result_is_named_not_aggregated(tmp_path, capsys):
    fake_sweep(tmp_path / "s", COMBOS)
    f = _metrics(tmp_path / "s")
    m = json.loads(f.read_text())
    m["runs"]["attack"]["actions_error"] = 0.9  # a better-looking number, by hand
    f.write_text(json.dumps(m))
    assert table3(tmp_path / "s") == 2
    line = one_error_line(capsys)
    assert f"{f}: sha256 " in line and "is not the" in line and "its run finished with (edited or damaged)" in line
    assert not (tmp_path / "s" / "table3.md").exists()


@pytest.mark.parametrize("value, shown", [(float("nan"), "nan"), (float("inf"), "inf")])
def test_a_non_finite_number_is_named(tmp_path, capsys, value, shown):
    fake_sweep(tmp_path / "s", COMBOS)
    m = json.loads(_metrics(tmp_path / "s").read_text())
    m["runs"]["attack"]["actions_error"] = value
    write_result(tmp_path / "s" / "0", m)  # as the run wrote it: its finished.json agrees
    assert table3(tmp_path / "s") == 2
    assert f"{_metrics(tmp_path / 's')}: runs.attack.actions_error={shown} is not a finite number" in \
        one_error_line(capsys)


def test_a_job_twice_is_refused_by_name(tmp_path, capsys):
    fake_sweep(tmp_path / "s", COMBOS)
    shutil.copytree(tmp_path / "s" / "1", tmp_path / "s" / "4")  # the same job twice: counted twice otherwise
    assert table3(tmp_path / "s") == 2
    line = one_error_line(capsys)
    assert f"{tmp_path / 's' / '4'} and {tmp_path / 's' / '1'} are the same job (experiment=straight, " \
           f"attack.eps=0.1, attack.T=25)" in line and "remove one" in line
    assert benchmark.main([str(tmp_path / "s")]) == 2
    assert "are the same job" in one_error_line(capsys)


@pytest.mark.parametrize("content, words", [
    (b"\xff\xfe{not utf-8", "not valid JSON ('utf-8' codec can't decode"),
    (b"[1, 2, 3]", "holds a JSON list, expected an object"),
    (b"{}", "lacks scenario"),
], ids=["not-utf8", "not-an-object", "empty-object"])
def test_a_malformed_result_is_one_line_naming_it(tmp_path, capsys, content, words):
    fake_sweep(tmp_path / "s", COMBOS)
    f = _metrics(tmp_path / "s")
    f.write_bytes(content)
    write_result_bytes_record(f)
    assert table3(tmp_path / "s") == 2
    assert f"{f}: {words}" in one_error_line(capsys)


def write_result_bytes_record(f):
    """finished.json for the bytes now in `f` (as if the run had written them)."""
    from advrl.io.results import write_finished

    write_finished(f.parent, "attack", f.name, "0" * 64, {})


@pytest.mark.parametrize("key", ["runs.attack.success", "runs.random.value_change_pct", "margin.n"])
def test_a_missing_nested_key_is_named(tmp_path, capsys, key):
    fake_sweep(tmp_path / "s", COMBOS)
    m = json.loads(_metrics(tmp_path / "s").read_text())
    *parents, leaf = key.split(".")
    node = m
    for p in parents:
        node = node[p]
    del node[leaf]
    (tmp_path / "s" / "0" / "metrics.json").write_text(json.dumps(m))
    write_result_bytes_record(_metrics(tmp_path / "s"))
    assert table3(tmp_path / "s") == 2
    assert f"{_metrics(tmp_path / 's')}: lacks {key}" in one_error_line(capsys)


@pytest.mark.parametrize("where, content, words", [
    ("0/.hydra/overrides.yaml", b"- a: [unclosed", "not a readable YAML file (ParserError"),
    ("0/.hydra/overrides.yaml", b"\xff\xfe- x", "not a readable YAML file (UnicodeDecodeError"),
    ("0/.hydra/overrides.yaml", b"{attack.eps: 0.1}", "not a list of overrides (key=value strings)"),
    ("multirun.yaml", b"hydra: {overrides: [unclosed", "not a readable YAML file"),
    ("multirun.yaml", b"\xff\xfehydra: 1", "not a readable YAML file (UnicodeDecodeError"),
    ("multirun.yaml", b"- just\n- a list\n", "not a Hydra multirun.yaml"),
    ("multirun.yaml", yaml.safe_dump({"hydra": {"overrides": {"task": "attack.eps=0.1,0.9"}}}).encode(),
     "not a Hydra multirun.yaml"),
], ids=["overrides-not-yaml", "overrides-not-utf8", "overrides-not-a-list", "multirun-not-yaml",
        "multirun-not-utf8", "multirun-a-list", "multirun-task-not-a-list"])
def test_a_corrupt_overrides_or_multirun_yaml_is_one_line_naming_it(tmp_path, capsys, where, content, words):
    fake_sweep(tmp_path / "s", COMBOS)
    f = tmp_path / "s" / where
    f.write_bytes(content)
    assert table3(tmp_path / "s") == 2
    assert f"{f}: {words}" in one_error_line(capsys)


def test_a_truncated_trajectories_npz_is_one_line_naming_it(tmp_path, capsys):
    runs = [("straight", 2), ("left", 2)]
    fake_fig3_sweep(tmp_path / "s", runs)
    f = tmp_path / "s" / "0" / "trajectories.npz"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    assert fig3.main([str(tmp_path / "s")]) == 2
    assert f"{f}: not a readable npz (" in one_error_line(capsys)
    with pytest.raises(Exception) as e:  # and one run given directly
        fig3.load_run(tmp_path / "s" / "0")
    assert str(f) in str(e.value) and type(e.value).__name__ == "ArtifactError"


def test_a_no_scenario_record_that_cannot_be_read_is_not_a_traceback(tmp_path, capsys):
    from tests.experiments.test_benchmark import fake_benchmark

    fake_benchmark(tmp_path / "s", infeasible=[("left", 102)])
    job = next(d for d in (tmp_path / "s").iterdir() if (d / "no_scenario.json").is_file())
    (job / "no_scenario.json").write_bytes(b"\xff\xfe")
    assert benchmark.main([str(tmp_path / "s")]) == 2
    assert "no metrics.json (failed or unfinished)" in one_error_line(capsys)
