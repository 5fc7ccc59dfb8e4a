"""A job directory holding another job's result (its metrics.json and finished.json copied in) does
not count for that job: the readers check the settings a result records against the job's own
overrides and config.yaml."""

from __future__ import annotations

import shutil

import yaml

from advrl.eval.sweep import load_job_results
from advrl.experiments import benchmark, tables
from tests.experiments.fake_jobs import write_result


def metrics(scenario="straight", seed=2, eps=0.3, T=15) -> dict:
    return {"scenario": scenario, "seed": seed, "mode": "closed_loop", "eps": eps, "T": T, "attack_loss": 0.1,
            "runs": {"benign": {"target_distance": 50.0},
                     "random": {"actions_error": 0.01, "value_change_pct": -1.0, "target_distance": 49.0},
                     "attack": {"actions_error": eps, "value_change_pct": -20.0, "attack_loss": 0.05,
                                "target_distance": 10.0, "success": True}},
            "runs_composite": {"attack": {"target_distance": 10.0, "success": True}},
            "margin": {"succeeded": 3, "n": 14}}


def job(root, i, overrides, result, config=None):
    d = root / str(i)
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    if config is not None:
        (d / "config.yaml").write_text(yaml.safe_dump(config))
    write_result(d, result)
    return d


def copy_result(src, dst):
    for name in ("metrics.json", "finished.json"):
        shutil.copy(src / name, dst / name)


def eps_sweep(root):
    """The issue's sweep: eps 0.3 and 0.9, the second job's directory holding the first's result."""
    root.mkdir(parents=True)
    (root / "multirun.yaml").write_text(yaml.safe_dump(
        {"hydra": {"overrides": {"task": ["+experiment=straight", "attack.eps=0.3,0.9", "attack.T=15"]}}}))
    first = job(root, 0, ["+experiment=straight", "attack.eps=0.3", "attack.T=15"], metrics(eps=0.3))
    second = job(root, 1, ["+experiment=straight", "attack.eps=0.9", "attack.T=15"], metrics(eps=0.9))
    copy_result(first, second)
    return root


def test_a_result_copied_from_another_job_is_named_and_not_counted(tmp_path, capsys):
    sweep = eps_sweep(tmp_path / "s")
    assert tables.main(["table3", str(sweep)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert "1 job(s) missing or broken: 1 (attack.eps=0.9)" in err
    assert "metrics.json records eps=0.3, but this job has override attack.eps=0.9" in err
    # aggregated anyway: eps 0.3 once, eps 0.9 not at all (the old reader counted 0.3 twice)
    assert tables.main(["table3", str(sweep), "--allow-missing"]) == 0
    md = (sweep / "table3.md").read_text()
    assert "| straight | - | 0.3 | 15 | 0.0500 | 0.3000 |" in md
    assert "(n=2)" not in md and "| 0.9 |" not in md


def test_the_jobs_config_yaml_catches_a_copy_its_overrides_do_not_name(tmp_path):
    """`+experiment=left` names no key of the result: the job's resolved config does (scenario.kind)."""
    root = tmp_path / "s"
    root.mkdir()
    straight = job(root, 0, ["+experiment=straight"], metrics("straight"),
                   config={"scenario": {"kind": "straight", "seed": 2}, "attack": {"eps": 0.3, "T": 15}})
    left = job(root, 1, ["+experiment=left"], metrics("left"),
               config={"scenario": {"kind": "left", "seed": 2}, "attack": {"eps": 0.3, "T": 15}})
    jobs = load_job_results(root)
    assert [j.problem for j in jobs] == [None, None]
    copy_result(straight, left)
    jobs = load_job_results(root)
    assert jobs[0].problem is None and jobs[1].metrics is None
    assert "records scenario='straight', but this job has config.yaml scenario.kind='left'" in jobs[1].problem


def test_the_benchmark_refuses_a_copied_seed(tmp_path, capsys):
    root = tmp_path / "b"
    root.mkdir()
    (root / "multirun.yaml").write_text(yaml.safe_dump(
        {"hydra": {"overrides": {"task": ["+experiment=straight", "scenario.seed=100,101"]}}}))
    first = job(root, 0, ["+experiment=straight", "scenario.seed=100"], metrics(seed=100))
    second = job(root, 1, ["+experiment=straight", "scenario.seed=101"], metrics(seed=101))
    assert benchmark.main([str(root)]) == 0
    copy_result(first, second)
    assert benchmark.main([str(root)]) == 2
    err = capsys.readouterr().err
    assert "records seed=100, but this job has override scenario.seed=101" in err, err


def test_a_result_of_another_attack_seed_is_named(tmp_path):
    """metrics.json records the attack seed (`attack_seed`; `seed` is the scenario's): a result made
    at seed=0 copied into the seed=1 job of the same window is not that job's."""
    root = tmp_path / "s"
    root.mkdir()
    first = job(root, 0, ["+experiment=straight", "seed=0"], {**metrics(), "attack_seed": 0})
    second = job(root, 1, ["+experiment=straight", "seed=1"], {**metrics(), "attack_seed": 1})
    assert [j.problem for j in load_job_results(root)] == [None, None]
    copy_result(first, second)
    jobs = load_job_results(root)
    assert jobs[0].problem is None and jobs[1].metrics is None
    assert "records attack_seed=0, but this job has override seed=1" in jobs[1].problem


def test_settings_compare_by_value_and_results_without_them_still_count(tmp_path):
    """eps=1 on the command line is the recorded 1.0; a quoted string is its text; a result that
    does not record a setting (made before it was recorded) is not refused for it."""
    root = tmp_path / "s"
    root.mkdir()
    job(root, 0, ["attack.eps=1", "attack.mode='closed_loop'", "scenario.seed=7"], metrics(seed=7, eps=1.0))
    job(root, 1, ["attack.objective=frame", "scenario.seed=8"], metrics(seed=8))  # records no objective
    job(root, 2, ["attack.mode=imagination", "scenario.seed=9"], metrics(seed=9))
    problems = [j.problem for j in load_job_results(root)]
    assert problems[:2] == [None, None]
    assert "records mode='closed_loop', but this job has override attack.mode=imagination" in problems[2]


def test_an_imagination_result_copied_into_a_job_of_the_other_unrolled_model_is_named(tmp_path):
    """attack.imagination is a recorded setting: a vae job's result in a render job's directory is
    refused; a closed-loop result (imagination null: its mode reads none) is its own job's."""
    root = tmp_path / "s"
    root.mkdir()
    vae = dict(metrics(), mode="imagination", imagination="vae")
    render = dict(metrics(), mode="imagination", imagination="render")
    closed = dict(metrics(seed=3), imagination=None)
    a = job(root, 0, ["+experiment=straight", "attack.mode=imagination", "attack.imagination=vae"], vae)
    b = job(root, 1, ["+experiment=straight", "attack.mode=imagination", "attack.imagination=render"], render)
    job(root, 2, ["+experiment=straight", "scenario.seed=3"], closed,
        config={"scenario": {"kind": "straight", "seed": 3}, "attack": {"mode": "closed_loop", "imagination": "render"}})
    assert [j.problem for j in load_job_results(root)] == [None, None, None]
    copy_result(a, b)
    jobs = load_job_results(root)
    assert jobs[0].problem is None and jobs[2].problem is None
    assert "records imagination='vae', but this job has override attack.imagination=render" in jobs[1].problem
