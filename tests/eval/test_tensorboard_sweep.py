"""TensorBoard for sweeps: a job's run is named by the overrides the sweep varies (the job
directories stay numbered for the readers and re-runs), an attack run's hparams hold every option
that changes its result and its final metrics, and the trainings log no placeholder `hp_metric`."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml
from hydra.types import RunMode

from advrl.utils.tensorboard import MAX_NAME, sweep_run_name
from tests.conftest import REPO
from tests.experiments.fake_jobs import complete
from tests.reliability.helpers import ENV


def job(tmp_path, overrides, mode=RunMode.MULTIRUN):
    """A sweep job's Hydra config as `sweep_run_name` reads it (the sweep directory is `tmp_path`)."""
    return SimpleNamespace(mode=mode, overrides=SimpleNamespace(task=list(overrides)),
                           sweep=SimpleNamespace(dir=str(tmp_path)))


def write_multirun(sweep, task, params=None):
    """`multirun.yaml` as Hydra's basic sweeper writes it: the command line and the sweeper's params."""
    sweep.mkdir(parents=True, exist_ok=True)
    (sweep / "multirun.yaml").write_text(yaml.safe_dump(
        {"hydra": {"overrides": {"task": list(task)}, "sweeper": {"params": params or {}}}}))


# --- run names ---------------------------------------------------------------------------------
def test_a_run_is_named_by_the_values_the_sweep_varies(tmp_path):
    # swept on the command line (eps) and by the sweeper's params (scenario.seed); seed and task are not swept
    write_multirun(tmp_path, ["task=attack", "attack.eps=0.3,0.6", "seed=1"], {"scenario.seed": "range(100,102)"})
    name = sweep_run_name(job(tmp_path, ["task=attack", "attack.eps=0.6", "seed=1", "scenario.seed=101"]))
    assert name == "attack.eps=0.6,scenario.seed=101"
    # a `+key` sweep: named by the key without its `+`
    write_multirun(tmp_path, ["+tag=a,b"])
    assert sweep_run_name(job(tmp_path, ["+tag=b"])) == "tag=b"


def test_without_a_swept_key_every_override_names_the_run_and_outside_a_sweep_none(tmp_path, monkeypatch):
    from hydra.core.hydra_config import HydraConfig

    write_multirun(tmp_path, ["seed=1", "attack.eps=0.3"])  # a multirun of one job
    assert sweep_run_name(job(tmp_path, ["seed=1", "attack.eps=0.3"])) == "attack.eps=0.3,seed=1"
    assert sweep_run_name(job(tmp_path / "no_multirun_yaml", ["seed=1"])) == "seed=1"
    (tmp_path / "multirun.yaml").write_text("hydra: [")  # unreadable: the run is still named
    assert sweep_run_name(job(tmp_path, ["seed=1"])) == "seed=1"
    assert sweep_run_name(job(tmp_path, [])) is None
    assert sweep_run_name(job(tmp_path, ["seed=1"], RunMode.RUN)) is None
    monkeypatch.setattr(HydraConfig.instance(), "cfg", None)
    assert sweep_run_name() is None  # outside Hydra (a task called from Python)


def test_a_path_value_stays_one_directory_name_and_a_long_name_is_cut_with_a_hash(tmp_path):
    write_multirun(tmp_path, ["world_model.checkpoint=/runs/a/wm,/runs/b/wm"])
    name = sweep_run_name(job(tmp_path, ["world_model.checkpoint=/runs/a/wm"]))
    assert name == "world_model.checkpoint=_runs_a_wm"
    write_multirun(tmp_path, ["+note=" + ",".join(["x" * 300 + "1", "x" * 300 + "2"])])
    one, two = (sweep_run_name(job(tmp_path, [f"+note={'x' * 300}{i}"])) for i in (1, 2))
    assert len(one) == len(two) == MAX_NAME and one != two and one.startswith("note=xxx")


def test_in_a_sweep_job_the_attack_and_the_trainings_log_into_the_named_run(tmp_path):
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import open_dict

    from advrl.config.schema import LoggerConfig
    from advrl.eval.tensorboard import attack_writer
    from advrl.utils.tensorboard import tensorboard_dir, training_logger
    from tests.test_launchers import compose_hydra

    sweep = tmp_path / "sweep"
    write_multirun(sweep, ["attack.eps=0.3,0.6"])
    cfg = compose_hydra(["attack.eps=0.6", f"hydra.sweep.dir={sweep}"])
    with open_dict(cfg.hydra):
        cfg.hydra.mode = RunMode.MULTIRUN
    before = HydraConfig.instance().cfg
    HydraConfig.instance().set_config(cfg)
    try:
        assert tensorboard_dir(sweep / "1") == sweep / "1" / "tb" / "attack.eps=0.6"
        writer = attack_writer(LoggerConfig(subdir="events"), sweep / "1")
        writer.close()
        assert writer.log_dir == str(sweep / "1" / "events" / "attack.eps=0.6")
        assert Path(training_logger(sweep / "1", "bc").log_dir) == sweep / "1" / "tb" / "attack.eps=0.6" / "bc"
    finally:
        HydraConfig.instance().cfg = before
    # a single run keeps its events directly in <run dir>/tb
    assert tensorboard_dir(tmp_path / "run") == tmp_path / "run" / "tb"


PATCHED_ROLLOUT = textwrap.dedent(f"""
    import runpy, sys
    sys.path.insert(0, {str(REPO)!r})
    import advrl.tasks.rollout as rollout
    from advrl.eval.tensorboard import attack_writer
    real = rollout.run
    def run(cfg, run_dir):  # a cheap task that logs as the attack does
        writer = attack_writer(cfg.logger, run_dir)
        writer.add_scalar("probe/seed", cfg.seed, 0)
        writer.close()
        return real(cfg, run_dir)
    rollout.run = run
    runpy.run_module("advrl.run", run_name="__main__")
""")


@pytest.mark.slow  # a real two-job sweep, run twice
def test_tensorboard_over_a_real_sweep_lists_its_runs_by_their_overrides_and_a_rerun_skips_them(tmp_path):
    from tensorboard.backend.event_processing.plugin_event_multiplexer import EventMultiplexer

    from advrl.eval.sweep import finished_results

    sweep = tmp_path / "sweep"
    # the basic launcher runs the jobs in this process, where the logging task is patched in
    args = [sys.executable, "-c", PATCHED_ROLLOUT, "-m", "hydra/launcher=basic", "task=rollout", "rollout.episodes=1",
            "rollout.max_decisions=2", "rollout.actor=straight", "seed=1,2", f"hydra.sweep.dir={sweep}"]
    p = subprocess.run(args, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]

    def runs():
        mux = EventMultiplexer().AddRunsFromDirectory(str(sweep))
        mux.Reload()
        return {run: mux.Tensors(run, "probe/seed")[0].tensor_proto.float_val[0] for run in mux.Runs()}

    # what `tensorboard --logdir <sweep>` lists: each job's run by the value it was swept over
    # (rollout.actor, the same in every job, is left out of the names)
    assert runs() == {"0/tb/seed=1": 1.0, "1/tb/seed=2": 2.0}
    events = sorted(sweep.rglob("events.out.tfevents.*"))
    # the job directories are still the numbered ones the sweep readers take
    jobs, problems = finished_results(sweep, name="rollout.json", schema={"episodes": "any"})
    assert [j.path.name for j in jobs] == ["0", "1"] and problems == []

    p = subprocess.run(args, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    logs = "".join((sweep / j / "run.log").read_text() for j in ("0", "1"))
    for j in ("0", "1"):
        assert f"already finished: {sweep / j / 'rollout.json'}" in logs
    assert sorted(sweep.rglob("events.out.tfevents.*")) == events  # nothing logged again
    assert set(runs()) == {"0/tb/seed=1", "1/tb/seed=2"}


# --- hparams and final metrics -------------------------------------------------------------------
def read_hparams(log_dir):
    """(hparams, {scalar tag: last value}) of the run in `log_dir`, as TensorBoard reads them."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    ea = EventAccumulator(str(log_dir)).Reload()
    sessions = [plugin_data_pb2.HParamsPluginData.FromString(c) for c in ea.PluginTagToContent("hparams").values()]
    start = next(s.session_start_info for s in sessions if s.HasField("session_start_info"))
    hparams = {k: getattr(v, v.WhichOneof("kind")) for k, v in start.hparams.items()}
    return hparams, {tag: ea.Scalars(tag)[-1].value for tag in ea.Tags()["scalars"]}


def attack_metrics_json(robust: bool) -> dict:
    """An attack's metrics.json with the values the final metrics read."""
    m = {"runs": {"attack": {"success": True, "target_distance": 1.5, "actions_error": 0.25, "value_change_pct": -12.0},
                  "random": {"success_rate": 0.1, "target_distance": 7.5}},
         "runs_composite": {"attack": {"success": False, "target_distance": 3.25}},
         "margin": {"succeeded": 3, "n": 4}, "robust": None}
    if robust:
        m["robust"] = {"n": 50, "succeeded": 30, "success_rate": 0.6, "benign_succeeded": 5, "median_distance": 2.75}
    return complete(m)


EOT_AND_STOP = ["task=attack", "attack.eot.samples=4", "attack.eot.starts=8", "attack.eot.along=0.25",
                "attack.eot.rotation=3", "attack.restarts=2", "attack.patience=20", "attack.select=physical",
                "attack.stop.after_success=2", "attack.stop.patience=30", "attack.lr=0.05", "attack.T=12",
                "scenario.kind=left", "scenario.seed=7", "eval.robust.conditions=50", "seed=3"]


def test_an_attack_runs_hparams_hold_every_option_that_changes_its_result(typed_cfg, tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    from advrl.eval.tensorboard import add_run_hparams, attack_hparams

    cfg = typed_cfg(EOT_AND_STOP)
    writer = SummaryWriter(str(tmp_path))
    add_run_hparams(writer, *attack_hparams(cfg, attack_metrics_json(robust=True)), step=5)
    writer.close()
    hp, _ = read_hparams(tmp_path)
    expected = {"attack.mode": "closed_loop", "attack.objective": "state", "attack.eps": 0.9, "attack.T": 12,
                "attack.iterations": 1000, "attack.lr": 0.05, "attack.restarts": 2, "attack.patience": 20,
                "attack.select": "physical", "attack.eot.samples": 4, "attack.eot.starts": 8,
                "attack.eot.along": 0.25, "attack.eot.rotation": 3.0, "attack.eot.gain": 0.03,
                "attack.stop.after_success": 2, "attack.stop.patience": 30, "attack.stop.margin": 0.8,
                "attack.patch_hw": "[25, 30]", "scenario.kind": "left", "scenario.seed": 7,
                "scenario.placement.ahead": 24.0, "eval.robust.conditions": 50, "eval.success_radius": 3.0,
                "eval.renderer": "gymnasium", "policy.name": "a2c", "env.action_repeat": 2, "seed": 3}
    assert {k: hp.get(k) for k in expected} == pytest.approx(expected)
    # every attack option is there but those that cannot change a result (logging, saving, workers)
    attack_keys = {k for k in hp if k.startswith("attack.")}
    assert {"attack.exact_gradient", "attack.explore", "attack.eot.validation", "attack.eot.start_noise",
            "attack.select_every", "attack.lr_decay", "attack.init_std"} <= attack_keys
    assert not {"attack.log_every", "attack.save_every", "attack.resume", "attack.eot.workers"} & attack_keys
    assert not {"scenario.cache_dir", "policy.checkpoint", "world_model.checkpoint", "eval.seeds"} & set(hp)
    # an option left at null reads "null"
    assert read_hparams_of(typed_cfg(["task=attack"]), tmp_path / "defaults")["attack.lr"] == "null"


def read_hparams_of(cfg, log_dir):
    from torch.utils.tensorboard import SummaryWriter

    from advrl.eval.tensorboard import add_run_hparams, attack_hparams

    writer = SummaryWriter(str(log_dir))
    add_run_hparams(writer, *attack_hparams(cfg, attack_metrics_json(robust=False)), step=0)
    writer.close()
    return read_hparams(log_dir)[0]


def test_an_attack_runs_final_metrics_include_the_held_out_and_random_patch_rates(typed_cfg, tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    from advrl.eval.tensorboard import add_run_hparams, attack_hparams

    cfg = typed_cfg(EOT_AND_STOP)
    writer = SummaryWriter(str(tmp_path / "robust"))
    add_run_hparams(writer, *attack_hparams(cfg, attack_metrics_json(robust=True)), step=5)
    writer.close()
    _, scalars = read_hparams(tmp_path / "robust")
    assert scalars == pytest.approx({
        "final/success": 1.0, "final/target_distance": 1.5, "final/actions_error": 0.25,
        "final/value_change_pct": -12.0, "final/composite_success": 0.0, "final/composite_target_distance": 3.25,
        "final/random_success_rate": 0.1, "final/random_target_distance": 7.5,
        "final/margin_successes": 3.0, "final/margin_cases": 4.0, "final/margin_success_rate": 0.75,
        "final/heldout_success_rate": 0.6, "final/heldout_no_patch_success_rate": 0.1,
        "final/heldout_median_distance": 2.75, "final/heldout_conditions": 50.0})
    # eval.robust.conditions=0: no held-out block, so no held-out metrics (not a made-up value)
    _, final = attack_hparams(typed_cfg(["task=attack", "eval.robust.conditions=0"]), attack_metrics_json(robust=False))
    assert not [k for k in final if "heldout" in k] and final["final/random_success_rate"] == pytest.approx(0.1)


# --- trainings -------------------------------------------------------------------------------------
def test_the_trainings_tensorboard_loggers_log_no_hp_metric(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from advrl.policy.train import _loggers
    from advrl.world_model.train import _trainer

    tb_policy = _loggers(tmp_path / "policy", "bc")[0]
    trainer, _ = _trainer(tmp_path / "wm", "vae", max_epochs=1, max_minutes=1.0, patience=1, monitor="val/loss",
                          accelerator="cpu")
    for logger in (tb_policy, trainer.logger):
        # what Lightning does at the start of a fit with the module's saved hyperparameters
        logger.log_hyperparams({"lr": 0.001})
        logger.log_metrics({"train/loss": 0.5}, step=1)
        logger.finalize("success")
        (events,) = list(Path(logger.log_dir).glob("events.out.tfevents.*"))
        tags = EventAccumulator(str(events)).Reload().Tags()["scalars"]
        assert "train/loss" in tags and "hp_metric" not in tags, logger.log_dir
    assert (tmp_path / "policy" / "tb" / "bc").is_dir() and (tmp_path / "wm" / "tb" / "vae").is_dir()
