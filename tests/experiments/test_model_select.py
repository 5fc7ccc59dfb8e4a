"""experiments/model_select.py: restarts (attack seeds) chosen by the unrolled model, the table
per window and kind, and its one-line refusals."""

from __future__ import annotations

import pytest

from advrl.config.schema import ConfigError
from advrl.experiments.model_select import agreement, check_one_setting, choose, main, table
from advrl.io import ArtifactError
from tests.test_attack_cli import run_cli


def rec(kind, window, seed, model, world, radius=3.0):
    return {"run": f"/s{seed}/{kind}{window}", "kind": kind, "window": window, "attack_seed": seed,
            "model": model, "world": world, "radius": radius}


def test_each_window_takes_the_run_the_model_puts_nearest_and_a_tie_the_lower_seed():
    windows = choose([rec("left", 100, 0, 4.0, 1.0), rec("left", 100, 1, 1.5, 9.0), rec("left", 100, 2, 2.0, 0.5),
                      rec("right", 101, 1, 2.0, 2.0), rec("right", 101, 0, 2.0, 8.0)])
    # the model's choice, not the world's: seed 1 (model 1.5) although seed 2 ends nearer in the world
    assert windows[("left", 100)]["chosen"]["attack_seed"] == 1
    assert windows[("right", 101)]["chosen"]["attack_seed"] == 0  # model 2.0 twice: the lower seed
    assert list(windows[("left", 100)]["runs"]) == [0, 1, 2]


def test_the_table_counts_the_choice_each_seed_alone_and_the_worlds_best_per_kind():
    windows = choose([rec("left", 100, 0, 4.0, 1.0), rec("left", 100, 1, 1.5, 9.0),
                      rec("left", 101, 0, 1.0, 2.0), rec("left", 101, 1, 3.0, 5.0),
                      rec("straight", 100, 0, 0.5, 0.4), rec("straight", 100, 1, 0.2, 3.5)])
    text = table(windows)
    assert "| left | 100 | 4.00 / 1.00 | 1.50 / 9.00 | 1 | 9.00 | no |" in text
    assert "| left | 101 | 1.00 / 2.00 | 3.00 / 5.00 | 0 | 2.00 | yes |" in text
    rows = {line.split(" | ")[0].strip("| "): line for line in text.splitlines() if line.startswith("| ")}
    # straight first (the benchmark's order); its chosen run (seed 1) ends 3.5 away: outside the radius
    assert text.index("| straight | 100 |") < text.index("| left | 100 |")
    assert rows["left"] == "| left | 2 | **1/2 (50%)** | 2/2 | 0/2 | 50% | 2/2 |"
    assert rows["straight"] == "| straight | 1 | **0/1 (0%)** | 1/1 | 0/1 | 50% | 1/1 |"
    assert rows["all"] == "| all | 3 | **1/3 (33%)** | 3/3 | 0/3 | 50% | 3/3 |"
    # agree: left 101 and straight 100 at seed 0; the model within 3 on five, the world confirms two;
    # all three windows split by the world, the model's choice a success on left 101 alone
    assert agreement(windows) == {"patches": 6, "agree": 2, "model_success": 5, "confirmed": 2,
                                  "mixed": 3, "mixed_chosen": 1}
    assert ("agree on success for 2 of 6 patches; the model puts 5 within the radius and the world confirms 2 "
            "of them. On the 3 windows where some but not all seeds' patches succeed in the world, the model's "
            "choice succeeds on 1.") in text


def test_a_window_twice_at_one_seed_is_refused_in_one_line():
    with pytest.raises(ArtifactError, match="left 100 at attack seed 0 twice"):
        choose([rec("left", 100, 0, 1.0, 1.0), rec("left", 100, 0, 2.0, 2.0)])


def _run(tmp_path, name, text):
    d = tmp_path / name
    d.mkdir()
    (d / "config.yaml").write_text(text)
    return d


def test_runs_may_differ_only_in_the_attack_seed_and_the_window(tmp_path):
    base = "task: attack\nseed: {s}\nscenario:\n  kind: {k}\n  seed: {w}\nattack:\n  iterations: {i}\npolicy:\n  train:\n    seed: {s}\n"
    a = _run(tmp_path, "a", base.format(s=0, k="left", w=100, i=400))
    b = _run(tmp_path, "b", base.format(s=1, k="right", w=101, i=400))
    c = _run(tmp_path, "c", base.format(s=2, k="left", w=100, i=200))
    check_one_setting([a, b])
    with pytest.raises(ConfigError, match=r"attack.iterations=200 where .* has 400: allowed to differ only in seed"):
        check_one_setting([a, b, c])


def test_a_directory_that_holds_no_run_exits_2_in_one_line(tmp_path, capsys):
    assert main([str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "neither an attack run" in err


@pytest.mark.slow  # two attack runs, then each patch unrolled by the model
def test_two_attack_seeds_of_one_window_give_the_models_choice_and_model_gaps_model_distance(tmp_path):
    import json

    from advrl.experiments import model_gap

    runs = []
    for seed in (0, 1):
        run = tmp_path / f"s{seed}"
        p = run_cli(["+experiment=straight", "attack.mode=imagination", "attack.iterations=2", "attack.T=10",
                     "eval.random_patches=1", "eval.robust.conditions=0", "eval.margin=false",
                     "attack.view.texels_per_unit=2", f"seed={seed}", f"scenario.cache_dir={tmp_path / 'cache'}",
                     f"hydra.run.dir={run}"])
        assert p.returncode == 0, p.stderr[-3000:]
        runs.append(run)
    assert main([str(r) for r in runs]) == 0
    records = json.loads((runs[0] / "model_select.json").read_text())
    assert [r["attack_seed"] for r in records] == [0, 1]
    for r, run in zip(records, runs, strict=True):
        assert r["model"] == pytest.approx(model_gap.measure(run)["model_attack"], abs=1e-6)
        assert r["world"] == json.loads((run / "metrics.json").read_text())["runs"]["attack"]["target_distance"]
    chosen = min(records, key=lambda r: (r["model"], r["attack_seed"]))
    assert f"| {chosen['attack_seed']} | {chosen['world']:.2f} |" in (runs[0] / "model_select.md").read_text()
