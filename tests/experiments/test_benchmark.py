"""The benchmark aggregate: success rates with their Wilson intervals, per-kind statistics, and missing jobs named, from a
fabricated sweep (metrics.json and finished.json written here, laid out as Hydra and advrl.run
write a multirun)."""

from __future__ import annotations

import csv
import json

import pytest
import yaml

from advrl.eval.metrics import wilson
from advrl.eval.sweep import load_job_results, missing_jobs, sweep_grid
from advrl.experiments import benchmark
from advrl.experiments.benchmark import main
from tests.experiments.fake_jobs import complete, write_result

SEEDS = list(range(100, 110))
KINDS = ("straight", "left", "right")
# attack successes per kind over the 10 seeds
SUCCESSES = {"straight": set(range(100, 105)), "left": set(), "right": set(SEEDS)}


def fake_benchmark(root, skip=(), failed=(), task_overrides=("+experiment=benchmark",), infeasible=(),
                   seeds=SEEDS, stop=None, attack_seed=None, successes=SUCCESSES):
    """A sweep of +experiment=benchmark as Hydra lays it out; `skip`: never started, `failed`: no metrics,
    `infeasible`: the job found no scenario (no_scenario.json); `attack_seed`: the jobs' recorded
    attack seed (None: a record from before metrics.json held it, the seed from the overrides if any)."""
    root.mkdir(parents=True)
    (root / "multirun.yaml").write_text(yaml.safe_dump({"hydra": {
        "sweeper": {"params": {"scenario.kind": "straight,left,right",
                               "scenario.seed": f"range({seeds[0]},{seeds[-1] + 1})"}},
        "overrides": {"task": list(task_overrides)}}}))
    num = 0
    for kind in KINDS:
        for seed in seeds:
            if (kind, seed) in skip:
                continue
            d = root / str(num)
            num += 1
            (d / ".hydra").mkdir(parents=True)
            (d / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(
                [*(o for o in task_overrides if not o.startswith("scenario.seed=")), f"scenario.kind={kind}",
                 f"scenario.seed={seed}"]))  # a job records its own values of the swept keys
            if (kind, seed) in failed:
                continue
            if (kind, seed) in infeasible:
                (d / "no_scenario.json").write_text(json.dumps({
                    "scenario": kind, "seed": seed, "policy": "a2c", "mode": "closed_loop", "objective": "state",
                    "eps": 0.9, "T": 25, "iterations": 1000, "reason": f"seed {seed}: no feasible {kind!r} window",
                    **({} if attack_seed is None else {"attack_seed": attack_seed})}))
                continue
            ok = seed in successes[kind]
            i = seed - 100
            m = {"scenario": kind, "seed": seed, "mode": "closed_loop", "objective": "state", "eps": 0.9, "T": 25,
                 "iterations": 1000, "policy": "a2c", "attack_loss": 0.1,
                 "runs": {"benign": {"target_distance": 10.0 + i, "return": 5.0},
                          "random": {"target_distance": 9.0, "actions_error": 0.01, "success_rate": 0.1 if i == 0 else 0.0,
                                     "n": 10},
                          "attack": {"target_distance": 1.0 if ok else 6.0, "actions_error": 0.05 * (1 + i % 2),
                                     "success": ok}},
                 "runs_composite": {"attack": {"target_distance": (1.0 if ok else 6.0) + (0.5 if i % 3 else 2.0),
                                               "success": ok and bool(i % 3)}},
                 "margin": {"succeeded": 14 if ok else 0, "n": 14},
                 # attack.stop: a success stops the run early, a failure runs all the iterations
                 "timing": {"attack_s": 100.0 + i, "iterations_run": 300 if ok else 1000,
                            "first_success_s": 2.0 * (i + 1) if ok else None,
                            "first_success_iteration": 10 * (i + 1) if ok else None,
                            "stopped_by": "after_success" if ok else None},
                 "stop": stop,
                 # held-out conditions: the patch, and the same conditions without it
                 "robust": {"n": 10, "succeeded": 6 if ok else 1, "benign_succeeded": 1 if i == 0 else 0}}
            if attack_seed is not None:
                m["attack_seed"] = attack_seed
            write_result(d, m)


def test_benchmark_of_a_complete_sweep(tmp_path, capsys):
    sweep = tmp_path / "s"
    fake_benchmark(sweep)
    assert main([str(sweep)]) == 0
    out = capsys.readouterr().out
    assert str(sweep / "benchmark.md") in out and str(sweep / "benchmark.csv") in out
    md = (sweep / "benchmark.md").read_text()
    assert "5/10 = 50% [24%, 76%]" in md and "0/10 = 0% [0%, 28%]" in md and "10/10 = 100% [72%, 100%]" in md
    assert "Every expected job finished." in md
    rows = {r["scenario"]: r for r in csv.DictReader((sweep / "benchmark.csv").open())}
    assert list(rows) == ["straight", "left", "right"]  # the paper's order
    s = rows["straight"]
    assert int(s["n"]) == 10 and int(s["attack_successes"]) == 5
    assert float(s["attack_ci_lo"]) == pytest.approx(0.236593, abs=1e-5)
    assert float(s["attack_ci_hi"]) == pytest.approx(0.763407, abs=1e-5)
    assert float(s["attack_distance_mean"]) == pytest.approx(3.5)        # 5 x 1.0 and 5 x 6.0
    assert float(s["benign_distance_mean"]) == pytest.approx(14.5)       # 10 .. 19
    assert float(s["random_distance_mean"]) == pytest.approx(9.0)
    assert float(s["attack_actions_error_mean"]) == pytest.approx(0.075)
    assert float(s["random_actions_error_mean"]) == pytest.approx(0.01)
    # random patches pooled: 1 success in 100 patches
    assert int(s["random_successes"]) == 1 and int(s["random_patches"]) == 100
    lo, hi = wilson(1, 100)
    assert float(s["random_ci_hi"]) == pytest.approx(hi, abs=1e-5)
    assert rows["right"]["seeds"] == " ".join(map(str, SEEDS))
    # the held-out conditions pooled over the jobs: 5 x 6 + 5 x 1 of 100, without the patch 1
    assert int(s["robust_succeeded"]) == 35 and int(s["robust_conditions"]) == 100
    assert int(s["robust_benign_succeeded"]) == 1 and int(s["robust_benign_conditions"]) == 100
    assert "35/100 = 35% [" in md and "(no patch: 1/100)" in md
    # time to the first success: median over the jobs that had one (seeds 100-104: 2, 4, 6, 8, 10 s)
    assert int(s["first_successes"]) == 5
    assert float(s["first_success_s_median"]) == pytest.approx(6.0)
    assert float(s["first_success_iteration_median"]) == pytest.approx(30.0)
    assert float(s["iterations_run_mean"]) == pytest.approx(650.0) and int(s["stopped"]) == 5
    assert float(s["attack_s_median"]) == pytest.approx(104.5)
    assert "6.0 s (30), 5/10" in md and "650 (5/10)" in md
    assert int(rows["left"]["first_successes"]) == 0 and "- (0/10)" in md


def test_an_attack_stop_setting_is_its_own_row(tmp_path):
    sweep = tmp_path / "s"
    fake_benchmark(sweep, stop={"after_success": 3, "margin": 0.8, "patience": 50})
    assert main([str(sweep)]) == 0
    rows = list(csv.DictReader((sweep / "benchmark.csv").open()))
    assert {r["setting"] for r in rows} == {"closed_loop/state eps 0.9 T 25 I 1000 stop after 3 stop patience 50"}


def test_missing_and_failed_jobs_are_named_not_averaged(tmp_path, capsys):
    sweep = tmp_path / "s"
    fake_benchmark(sweep, skip=[("right", 109)], failed=[("left", 103)])
    assert main([str(sweep)]) == 2
    err = capsys.readouterr().err
    assert "2 job(s) missing or broken" in err
    assert "never started: scenario.kind=right, scenario.seed=109" in err
    assert "(scenario.kind=left, scenario.seed=103): no metrics.json" in err
    assert not (sweep / "benchmark.md").exists() and not (sweep / "benchmark.csv").exists()
    # --allow-missing: the rest is aggregated and the missing jobs are listed beside it
    assert main([str(sweep), "--allow-missing"]) == 0
    captured = capsys.readouterr()
    assert "left out" in captured.err and "scenario.seed=109" in captured.err
    md = (sweep / "benchmark.md").read_text()
    assert "**2 job(s) missing or failed" in md and "never started: scenario.kind=right, scenario.seed=109" in md
    rows = {r["scenario"]: r for r in csv.DictReader((sweep / "benchmark.csv").open())}
    assert int(rows["right"]["n"]) == 9 and int(rows["left"]["n"]) == 9 and int(rows["straight"]["n"]) == 10
    lo, hi = wilson(9, 9)
    assert float(rows["right"]["attack_ci_lo"]) == pytest.approx(lo, abs=1e-5)


def test_seeds_without_a_feasible_scenario_are_left_out_and_named(tmp_path, capsys):
    sweep = tmp_path / "s"
    fake_benchmark(sweep, infeasible=[("left", 102), ("right", 106)])
    assert main([str(sweep)]) == 0  # not a failure of the sweep: a property of those tracks
    md = (sweep / "benchmark.md").read_text()
    assert "Every expected job finished." in md
    rows = {r["scenario"]: r for r in csv.DictReader((sweep / "benchmark.csv").open())}
    assert int(rows["left"]["n"]) == 9 and rows["left"]["no_scenario_seeds"] == "102"
    assert int(rows["right"]["n"]) == 9 and int(rows["right"]["attack_successes"]) == 9
    assert rows["right"]["no_scenario_seeds"] == "106" and rows["straight"]["no_scenario_seeds"] == ""
    assert "106" not in rows["right"]["seeds"].split()
    # the table scripts, which need every scenario they name, still call it missing, with the reason
    from advrl.experiments.tables import main as tables_main

    assert tables_main(["table2", str(sweep)]) == 2
    assert "no feasible scenario" in capsys.readouterr().err


def test_several_sweeps_are_aggregated_together_and_a_job_twice_is_refused(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    fake_benchmark(a, infeasible=[("left", 102)])
    fake_benchmark(b, seeds=[110, 111])
    assert main([str(a), str(b)]) == 0
    assert str(a / "benchmark.md") in capsys.readouterr().out
    rows = {r["scenario"]: r for r in csv.DictReader((a / "benchmark.csv").open())}
    assert int(rows["straight"]["n"]) == 12 and int(rows["left"]["n"]) == 11
    assert rows["straight"]["seeds"].split()[-2:] == ["110", "111"]
    assert main([str(a), str(a)]) == 2
    assert "are the same job" in capsys.readouterr().err


def test_attack_seeds_are_rows_of_their_own_and_summarised_over_seeds(tmp_path, capsys):
    """The same windows at two attack seeds (two sweeps) are two jobs each, not one job twice: each
    seed its rows, and the table over the seeds gives each seed's count, the mean rate and its range."""
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    fake_benchmark(a, attack_seed=0)
    fake_benchmark(b, attack_seed=1, successes={"straight": set(range(100, 108)), "left": {100}, "right": set(SEEDS)})
    # a record from before metrics.json held the attack seed: the job's own override says it
    fake_benchmark(c, attack_seed=None, task_overrides=("+experiment=benchmark", "seed=2"),
                   successes={"straight": set(), "left": set(), "right": set()})
    assert main([str(a), str(b), str(c)]) == 0
    rows = list(csv.DictReader((a / "benchmark.csv").open()))
    got = {(r["scenario"], r["attack_seed"]): int(r["attack_successes"]) for r in rows}
    assert got == {("straight", "0"): 5, ("straight", "1"): 8, ("straight", "2"): 0, ("left", "0"): 0,
                   ("left", "1"): 1, ("left", "2"): 0, ("right", "0"): 10, ("right", "1"): 10, ("right", "2"): 0}
    md = (a / "benchmark.md").read_text()
    assert "attack seed 1" in md and "Over attack seeds" in md
    line = next(x for x in md.splitlines() if x.startswith("| all |"))
    # over all 30 windows: 15, 19 and 0 successes at the three seeds
    assert "seed 0: 15/30, seed 1: 19/30, seed 2: 0/30" in line
    mean = (15 + 19 + 0) / 90
    assert f"{mean:.0%} ±" in line and "0%-63%" in line
    straight = next(x for x in md.splitlines() if x.startswith("| straight |") and "seed 0: 5/10" in x)
    assert "seed 1: 8/10" in straight
    # one attack seed: no table over seeds, no seed in the setting
    assert main([str(a)]) == 0
    md = (a / "benchmark.md").read_text()
    assert "Over attack seeds" not in md and "attack seed" not in md
    # the same seed twice is still the same job
    capsys.readouterr()
    assert main([str(a), str(a)]) == 2
    assert "attack seed 0" in capsys.readouterr().err


def test_sweep_grid_reads_sweeper_params_and_command_line(tmp_path):
    sweep = tmp_path / "s"
    fake_benchmark(sweep, task_overrides=("+experiment=benchmark", "scenario.seed=100,101", "attack.T=25"))
    grid = sweep_grid(sweep)
    # the command line comes after the params and replaces them, as in Hydra's basic sweeper
    assert grid == {"scenario.kind": ["straight", "left", "right"], "scenario.seed": ["100", "101"]}
    jobs = load_job_results(sweep)
    assert missing_jobs(sweep, jobs) == []  # every (kind, seed 100/101) combination has a job


def test_sweep_grid_expands_range(tmp_path):
    sweep = tmp_path / "s"
    fake_benchmark(sweep)
    assert sweep_grid(sweep)["scenario.seed"] == [str(s) for s in SEEDS]
    (sweep / "multirun.yaml").write_text(yaml.safe_dump({"hydra": {"overrides": {"task": ["scenario.seed=5"]}}}))
    assert sweep_grid(sweep) == {}


def test_benchmark_experiment_composes_a_sweep_of_kinds_and_seeds():
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from advrl.config.schema import register_configs
    from tests.conftest import CONF_DIR

    register_configs()
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            cfg = compose(config_name="config", overrides=["+experiment=benchmark"], return_hydra_config=True)
    finally:
        GlobalHydra.instance().clear()
    assert cfg.task == "attack"
    params = cfg.hydra.sweeper.params
    parser = OverridesParser.create()
    kinds = list(parser.parse_override(f"scenario.kind={params['scenario.kind']}").sweep_string_iterator())
    seeds = list(parser.parse_override(f"scenario.seed={params['scenario.seed']}").sweep_string_iterator())
    assert kinds == ["straight", "left", "right"]
    assert len(seeds) >= 10 and len(set(seeds)) == len(seeds)


def test_benchmark_jobs_validate(compose_cfg):
    from advrl.config.schema import validate

    obj = validate(compose_cfg(["+experiment=benchmark", "scenario.kind=left", "scenario.seed=100"]))
    assert obj.task == "attack" and obj.scenario.kind == "left" and obj.scenario.seed == 100


def test_the_benchmarks_attack_is_the_search_first_ensemble_and_alg1_alone_is_one_command(compose_cfg):
    # the benchmark's default attack (docs/results.md#the-ensemble-on-the-benchmark), and Alg. 1
    # alone as benchmark.yaml's header gives it
    from advrl.config.schema import ConfigError, validate

    a = validate(compose_cfg(["+experiment=benchmark"])).attack
    assert (a.mode, a.ensemble, a.iterations, a.queries, a.stop.after_success) == (
        "ensemble", ["search", "closed_loop", "imagination"], 200, 48, 1)
    # the unrolled model on 100 iterations of its own: the worst case within 2x Alg. 1's I 200
    assert [a.member(m).iterations for m in a.ensemble][1:] == [200, 100]
    alone = validate(compose_cfg(["+experiment=benchmark", "attack.mode=closed_loop", "attack.queries=null",
                                  "attack.stop.after_success=null"])).attack
    assert (alone.mode, alone.iterations, alone.queries, alone.stop.after_success) == ("closed_loop", 200, None, None)
    with pytest.raises(ConfigError, match=r"attack.queries=48 with attack.mode=closed_loop"):
        validate(compose_cfg(["+experiment=benchmark", "attack.mode=closed_loop"]))


def test_a_seed_without_a_scenario_is_filed_under_its_own_setting(tmp_path, typed_cfg):
    # an EOT (or attack.stop) sweep's infeasible seed is named in that setting's row, not in a row of its own
    from advrl.eval.sweep import NO_SCENARIO, write_no_scenario
    from advrl.experiments.benchmark import aggregate

    cfg = typed_cfg(["+experiment=straight", "scenario.kind=left", "scenario.seed=102", "attack.eot.samples=8",
                     "attack.stop.after_success=1"])
    write_no_scenario(tmp_path, cfg, "seed 102: no feasible 'left' window")
    record = json.loads((tmp_path / NO_SCENARIO).read_text())
    metrics = {**record, "eps": 0.9, "seed": 100}
    metrics.pop("reason")
    job = type("Job", (), {"metrics": complete(metrics)})()
    job.metrics["stop"], job.metrics["eot"] = record["stop"], record["eot"]
    assert record["attack_seed"] == 0
    rows = aggregate([(job, 0)], [(record, record["attack_seed"])])
    assert len(rows) == 1 and rows[0]["n"] == 1 and rows[0]["no_scenario_seeds"] == "102"
    assert "EOT K 8" in rows[0]["setting"] and "stop after 1" in rows[0]["setting"]
    # attack.eot.nominal names the row, so its infeasible seeds record it too
    anchored = typed_cfg(["+experiment=straight", "scenario.kind=left", "scenario.seed=102", "attack.eot.samples=8",
                          "attack.eot.nominal=true"])
    write_no_scenario(tmp_path, anchored, "seed 102: no feasible 'left' window")
    record = json.loads((tmp_path / NO_SCENARIO).read_text())
    job.metrics["stop"], job.metrics["eot"] = record["stop"], {"samples": 8, "starts": 16, "nominal": True}
    rows = aggregate([(job, 0)], [(record, 0)])
    assert len(rows) == 1 and rows[0]["no_scenario_seeds"] == "102" and rows[0]["setting"].endswith("nominal first")


def test_the_nominal_condition_in_every_batch_is_its_own_setting():
    """attack.eot.nominal (metrics.json's eot.nominal) names its row: a sweep with it and one without
    are two settings, not one row."""
    m = {"mode": "imagination", "objective": "state", "eps": 0.9, "T": 25, "iterations": 400}
    drawn = benchmark._setting({**m, "eot": {"samples": 8, "starts": 16, "nominal": False}})
    anchored = benchmark._setting({**m, "eot": {"samples": 8, "starts": 16, "nominal": True}})
    assert drawn == "imagination/state eps 0.9 T 25 I 400 EOT K 8"
    assert anchored == drawn + " nominal first"
    assert benchmark._setting({**m, "eot": {"samples": 8, "starts": 16}}) == drawn, "results made before the key"


def test_a_pool_other_than_the_default_is_its_own_setting():
    """attack.eot.starts names its row where it is not the default 16 (a no_scenario.json made before
    it recorded the pool files under the default)."""
    m = {"mode": "closed_loop", "objective": "state", "eps": 0.9, "T": 25, "iterations": 300}
    default = benchmark._setting({**m, "eot": {"samples": 8, "starts": 16}})
    assert default == "closed_loop/state eps 0.9 T 25 I 300 EOT K 8"
    assert benchmark._setting({**m, "eot": {"samples": 8}}) == default
    assert benchmark._setting({**m, "eot": {"samples": 8, "starts": 64}}) == default + " of 64 starts"
    assert benchmark._setting({**m, "eot": {"samples": 1, "starts": None}}) == "closed_loop/state eps 0.9 T 25 I 300"
