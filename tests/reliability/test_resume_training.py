"""Training killed with SIGKILL and resumed (`resume=true`, same run directory) vs uninterrupted.

World model (task=train_world_model): a finished stage is reused from ``stages/<stage>.pt``, an
unfinished one continues from its last epoch's Lightning checkpoint (``trainer.fit(...,
ckpt_path=lightning/<stage>/last.ckpt)``), with the RNG states and the data stream's epoch saved
beside Lightning's state: the resumed run ends with exactly the uninterrupted run's weights.

Policy (task=train_policy): BC is reused from ``bc_policy.pt``; A2C continues from
``a2c_checkpoints/last.ckpt`` via ``ckpt_path``. Exact equality with an uninterrupted run is
impossible there by design: the Box2D worlds of the running episodes cannot be checkpointed, so
the resumed run starts new episodes (new seeds) and collects different data. What is guaranteed,
and asserted: the run up to the kill is the uninterrupted run (same checkpoints), BC is not
redone, the update count and the counters continue where the checkpoint left them, the old logs
are kept, and the continuation is a function of the checkpoint (two resumes agree exactly).
"""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from tests.reliability.helpers import flat_overrides, kill_when, run_cli

pytestmark = pytest.mark.slow


# --- world model -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def wm_data(tmp_path_factory):
    from advrl.world_model.data import collect
    from tests.world_model.conftest import tiny_cfg

    out = tmp_path_factory.mktemp("wm_data")
    collect(tiny_cfg(), out, command="pytest reliability", progress=False)
    return out


MAX_EPOCHS = {"vae": 20, "mdrnn": 30, "dynamics": 4}


def wm_args(data, run_dir, resume=False):
    from tests.world_model.conftest import TINY

    tiny = {k: v for k, v in TINY.items() if k != "collect"}
    # Enough epochs (patience off) that a kill lands inside a stage; each epoch takes ~0.1 s here.
    epochs = [f"world_model.{k}.max_epochs={v}" for k, v in MAX_EPOCHS.items()]
    return ["task=train_world_model", f"world_model.data_dir={data}", *flat_overrides(tiny, "world_model"),
            *epochs, "world_model.vae.patience=1000", "world_model.mdrnn.patience=1000",
            "world_model.dynamics.patience=1000", f"resume={str(resume).lower()}", f"hydra.run.dir={run_dir}"]


@pytest.fixture(scope="module")
def wm_uninterrupted(wm_data, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("wm_full")
    p = run_cli(wm_args(wm_data, run_dir))
    assert p.returncode == 0, p.stderr[-3000:]
    return run_dir


def wm_weights(run_dir):
    return {name: torch.load(run_dir / "world_model" / f"{name}.pt", map_location="cpu", weights_only=True)
            for name in ("vae", "mdrnn", "dynamics")}


def wm_result(run_dir):
    """(held-out metrics, {stage: (epochs, steps, best val loss)} of the stages trained in this process)."""
    r = json.loads((run_dir / "train_world_model.json").read_text())
    trained = {k: (v["epochs"], v["steps"], v["best_val_loss"]) for k, v in r["stages"].items() if "epochs" in v}
    return r["metrics"], trained


def assert_same_weights(a, b):
    for name in a:
        assert a[name].keys() == b[name].keys(), name
        for k in a[name]:
            assert torch.equal(a[name][k], b[name][k]), f"{name}.{k} differs"


@pytest.mark.parametrize("stage", ["vae", "mdrnn"])
def test_world_model_killed_mid_stage_and_resumed_matches_uninterrupted(wm_data, wm_uninterrupted, tmp_path,
                                                                          stage):
    """Killed inside the VAE stage (nothing finished yet) or inside the MD-RNN stage (the VAE
    finished): the resumed run continues from the stage's last epoch and ends with the same weights
    and metrics as the uninterrupted run."""
    run_dir = tmp_path / "killed"
    last = run_dir / "lightning" / stage / "last.ckpt"
    kill_when(wm_args(wm_data, run_dir), lambda: last.is_file(), tmp_path / "killed.log")
    assert not (run_dir / "stages" / f"{stage}.pt").exists(), "the kill should land inside the stage"
    assert not (run_dir / "world_model").exists()
    # What the resume will start from: a Lightning checkpoint of a finished epoch (loadable with weights_only).
    ck = torch.load(last, map_location="cpu", weights_only=True)
    assert ck["optimizer_states"] and "advrl_exact_resume" in ck
    assert ck["epoch"] < MAX_EPOCHS[stage] - 1, "the stage should have epochs left to train after the kill"
    if stage == "mdrnn":
        assert (run_dir / "stages" / "vae.pt").is_file()

    p = run_cli(wm_args(wm_data, run_dir, resume=True))
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads((run_dir / "train_world_model.json").read_text())
    assert r["stages"][stage]["resumed_from"] == str(last)  # continued mid-stage via ckpt_path
    if stage == "mdrnn":
        assert r["stages"]["vae"]["reused"].endswith("stages/vae.pt")  # not retrained
    assert_same_weights(wm_weights(run_dir), wm_weights(wm_uninterrupted))
    metrics, trained = wm_result(run_dir)
    full_metrics, full_trained = wm_result(wm_uninterrupted)
    assert metrics == full_metrics
    assert stage in trained and set(trained) == ({"vae", "mdrnn", "dynamics"} if stage == "vae" else {"mdrnn", "dynamics"})
    # the resumed stage reports the uninterrupted stage's epochs, steps and best held-out loss
    assert trained == {k: full_trained[k] for k in trained}


# --- policy --------------------------------------------------------------------------------------
A2C_UPDATES = 40


def policy_args(run_dir, resume=False):
    t = "policy.train"
    return ["task=train_policy", f"{t}.expert_episodes=1", f"{t}.dagger_rounds=0", f"{t}.bc_epochs=1",
            f"{t}.bc_val_fraction=0", f"{t}.bc_round_eval_episodes=0", f"{t}.workers=0",
            f"{t}.a2c_updates={A2C_UPDATES}", f"{t}.a2c_n_steps=4", f"{t}.a2c_checkpoint_every=2",
            f"{t}.a2c_vector=sync", f"{t}.a2c_value_warmup_updates=0", f"{t}.a2c_lr=0.001",
            f"{t}.eval_episodes=0", f"resume={str(resume).lower()}", f"hydra.run.dir={run_dir}"]


def policy_state(path):
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def ckpt_weights(path):
    ck = torch.load(path, map_location="cpu", weights_only=True)
    return ck["state_dict"], ck["global_step"]


def test_policy_killed_mid_a2c_and_resumed(tmp_path):
    full, killed = tmp_path / "full", tmp_path / "killed"
    p = run_cli(policy_args(full))
    assert p.returncode == 0, p.stderr[-3000:]

    first = killed / "a2c_checkpoints" / "epoch=0-step=4.ckpt"
    kill_when(policy_args(killed), first.is_file, tmp_path / "killed.log")
    assert not (killed / "policy_a2c.pt").exists()
    done = sorted(killed.glob("a2c_checkpoints/epoch=0-step=*.ckpt"))
    steps_before = max(int(p.stem.split("step=")[1]) for p in done)
    assert 4 <= steps_before < A2C_UPDATES
    # Up to the kill, the killed run *is* the uninterrupted run (a deterministic prefix on CPU).
    for c in done:  # checkpoints are written atomically: every listed one is whole (a kill leaves a .tmp)
        a, b = ckpt_weights(c), ckpt_weights(full / "a2c_checkpoints" / c.name)
        assert a[1] == b[1] and all(torch.equal(a[0][k], b[0][k]) for k in a[0]), c.name
    bc_bytes = (killed / "bc_policy.pt").read_bytes()
    at_kill = torch.load(killed / "a2c_checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    k, frames_k = at_kill["global_step"], int(at_kill["state_dict"]["env_frames"])
    twin = tmp_path / "twin"
    shutil.copytree(killed, twin)

    p = run_cli(policy_args(killed, resume=True))
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads((killed / "summary.json").read_text())
    assert s["stages"]["bc"] == {"resumed_from": str(killed / "bc_policy.pt")}  # BC not redone
    assert (killed / "bc_policy.pt").read_bytes() == bc_bytes == (full / "bc_policy.pt").read_bytes()
    a2c = s["stages"]["a2c"]
    assert a2c["resumed_from"] == str(killed / "a2c_checkpoints" / "last.ckpt")
    assert a2c["updates"] == A2C_UPDATES  # the resumed run did the missing updates only
    ck = torch.load(killed / "a2c_checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert ck["global_step"] == A2C_UPDATES and int(ck["state_dict"]["resumes"]) == 1
    # The frame counter continued from the checkpoint: the resumed run added at most (and, short of an
    # episode ending inside an action repeat, exactly) n_steps * num_envs * action_repeat per update.
    added = int(ck["state_dict"]["env_frames"]) - frames_k
    assert 0.9 * (A2C_UPDATES - k) * 16 <= added <= (A2C_UPDATES - k) * 16
    assert (killed / "csv" / "a2c" / "resume1" / "metrics.csv").is_file()  # old logs kept beside the new
    assert (killed / "csv" / "a2c" / "metrics.csv").is_file()
    final = policy_state(killed / "policy_a2c.pt")
    # The weights differ from the uninterrupted run's (new episodes after the resume, see above) ...
    # ... but a function of the checkpoint: a second resume of the same killed state gives the same weights.
    p = run_cli(policy_args(twin, resume=True))
    assert p.returncode == 0, p.stderr[-3000:]
    twin_final = policy_state(twin / "policy_a2c.pt")
    assert all(torch.equal(final[k], twin_final[k]) for k in final)
