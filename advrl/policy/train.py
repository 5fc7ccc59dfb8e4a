"""Train our driving policy (expert -> behaviour cloning + DAgger -> A2C) and evaluate policies.

`train_policy(cfg, run_dir)` runs the stages of a `PolicyTrainConfig` (each skippable), shows
progress (tqdm for rollouts, Lightning's bar for training), logs to TensorBoard and CSV under
``run_dir``, and writes ``run_dir/policy_a2c.pt`` with its manifest (``policy_a2c.json``).

`evaluate_policy(policy, seeds, action_repeat, renderer, device)` drives one deterministic full
episode per seed (Beta-mean actions) and returns the raw env returns.

Evaluation convention (ours, and the one behind ``shared/external/README.md``): one episode per
seed, ``env.reset(seed=s)``, the 4-frame stack padded with the reset frame, every decision the
Beta mean repeated for ``action_repeat`` physics frames, the raw env reward summed over the whole
episode (<= 1000 frames; no reward shaping, no early stop, no skipped zoom frames).

The paper PPO's README figures on seeds 7001-7005 (888, 662, 917, 889, 910; mean 853) come out
exactly with two float details: the gray frame computed in float64 as the official ``rgb2gray``
does (``np.dot(rgb, [0.299, 0.587, 0.114]) / 128 - 1``, then ``.float()``), and torch running the
CNN on 2 intra-op threads (this machine's default). ``make_agent_env`` computes the gray in
float32; with it the same policy gets 892, 896, 918, 924, 868 (2 threads; mean 900) or 929, 889,
918, 924, 893 (1 thread; mean 910). Nothing is wrong in either: the differences are < 1e-6 per
pixel, but the closed loop is chaotic and a single episode's return moves by up to 230 points
(seed 7002: 662 vs 896). Five seeds are too few to rank policies; we report 20 (10000-10019).
`evaluate_policy(..., gray_dtype="float64", num_threads=2)` is the README's measurement.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
import time
from dataclasses import fields
from datetime import timedelta
from pathlib import Path

import gymnasium as gym
import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from advrl.envs.wrappers import make_agent_env
from advrl.io.checkpoint_io import AtomicCheckpointIO, check_resumable
from advrl.policy.checkpoint import (
    CheckpointError,
    load_policy,
    save_policy_checkpoint,
    update_manifest,
    write_json_atomic,
)
from advrl.policy.config import PolicyTrainConfig
from advrl.policy.networks import BetaActorCritic
from advrl.utils.device import torch_threads

log = logging.getLogger(__name__)

COMMAND = "python -m advrl.run task=train_policy"


# --- evaluation ------------------------------------------------------------------------------------
def _gray64(rgb: np.ndarray) -> np.ndarray:
    """The official code's rgb2gray: float64 dot product, then float32 (as torch's .float())."""
    return (np.dot(rgb[..., :], [0.299, 0.587, 0.114]) / 128.0 - 1.0).astype(np.float32)


def make_eval_env(
    action_repeat: int, renderer: str, frame_stack: int = 4, gray_dtype: str = "float32"
) -> gym.Env:
    """`make_agent_env`, or with ``gray_dtype="float64"`` the same stack with the official rgb2gray.

    The two differ by float rounding only (< 1e-6 per pixel), but CarRacing's closed loop is
    chaotic: a single episode's return can change by hundreds (see docs in `evaluate_policy`).
    """
    if gray_dtype == "float32":
        return make_agent_env(action_repeat, renderer, frame_stack=frame_stack)
    if gray_dtype != "float64":
        raise ValueError(f"gray_dtype={gray_dtype!r}: allowed float32, float64")
    return make_agent_env(action_repeat, renderer, frame_stack=frame_stack, to_gray=_gray64)


def _summary(returns, **extra) -> dict:
    r = np.asarray(returns, dtype=np.float64)
    return {"returns": [round(float(x), 2) for x in r], "mean": float(r.mean()) if len(r) else float("nan"),
            "std": float(r.std()) if len(r) else float("nan"), **extra}  # fmt: skip


def evaluate_policy(
    policy: BetaActorCritic,
    seeds,
    action_repeat: int,
    renderer: str = "gymnasium",
    device: str | torch.device = "cpu",
    gray_dtype: str = "float32",
    num_threads: int | None = None,
    desc: str = "eval",
) -> dict:
    """One deterministic episode per seed; ``{"returns", "mean", "std", "seeds", "frames", ...}``.

    Convention: raw env reward summed over the whole episode (up to 1000 physics frames, no reward
    shaping and no early stop); the frame stack is padded with the reset frame; every decision
    repeats the Beta-mean action for `action_repeat` frames. `gray_dtype="float64"` and
    ``num_threads=2`` reproduce the paper PPO figures of ``shared/external/README.md`` exactly.
    """
    policy = policy.to(device).eval()
    seeds = [int(s) for s in seeds]
    returns, frames = [], []
    env = make_eval_env(
        action_repeat, renderer, frame_stack=policy.cnn_base[0].in_channels, gray_dtype=gray_dtype
    )
    t0 = time.perf_counter()
    with torch_threads(num_threads), torch.no_grad():
        bar = tqdm(seeds, desc=desc, unit="ep")
        for seed in bar:
            obs, _ = env.reset(seed=seed)
            total, n = 0.0, 0
            while True:
                a = policy.act(torch.as_tensor(obs, device=device).unsqueeze(0))[0].cpu().numpy()
                obs, r, terminated, truncated, info = env.step(a)
                total += float(r)
                n += int(info.get("frames", action_repeat))
                if terminated or truncated:
                    break
            returns.append(total)
            frames.append(n)
            bar.set_postfix(ret=f"{total:.0f}", mean=f"{np.mean(returns):.0f}")
    env.close()
    return _summary(returns, seeds=seeds, frames=frames, action_repeat=action_repeat, renderer=renderer,
                    gray_dtype=gray_dtype, seconds=round(time.perf_counter() - t0, 1))  # fmt: skip


def evaluate_expert(
    seeds, action_repeat: int = 2, renderer: str = "gymnasium", expert_params: dict | None = None
) -> dict:
    """The privileged expert's returns, same convention as `evaluate_policy`."""
    from advrl.policy.expert import ExpertParams, PurePursuitExpert

    seeds = [int(s) for s in seeds]
    env = make_agent_env(action_repeat, renderer)
    returns = []
    for seed in tqdm(seeds, desc="expert", unit="ep"):
        env.reset(seed=seed)
        expert = PurePursuitExpert(ExpertParams(**(expert_params or {})))
        total = 0.0
        while True:
            _, r, terminated, truncated, _ = env.step(expert.act(env))
            total += float(r)
            if terminated or truncated:
                break
        returns.append(total)
    env.close()
    return _summary(returns, seeds=seeds, action_repeat=action_repeat, renderer=renderer)


# --- training --------------------------------------------------------------------------------------
def _loggers(run_dir: Path, name: str, version: str = ""):
    from lightning.pytorch.loggers import CSVLogger

    from advrl.utils.tensorboard import training_logger

    return [
        training_logger(run_dir, name, version),
        CSVLogger(str(run_dir / "csv"), name=name, version=version),
    ]


def _shared_kwargs(trainer_kwargs: dict | None, **stage) -> dict:
    """The stage's own values of the shared Trainer keywords, overridden by the `trainer` group's
    (`trainer_kwargs`) where those are not None."""
    return {**stage, **{k: v for k, v in (trainer_kwargs or {}).items() if v is not None}}


def _trainer(
    run_dir: Path, name: str, device: str, version: str = "", log_every_n_steps: int = 10,
    trainer_kwargs: dict | None = None, **kw,
) -> L.Trainer:
    """A stage's Trainer. `trainer_kwargs`: the `trainer` group's keywords (log_every_n_steps,
    gradient_clip_val, enable_progress_bar, deterministic); a None value keeps the stage's own
    (`log_every_n_steps`; Lightning's defaults for the others). `kw`: the stage's other keywords."""
    accelerator = "auto" if device == "auto" else ("gpu" if device.startswith("cuda") else device)
    return L.Trainer(
        accelerator=accelerator,
        devices=1,
        logger=_loggers(run_dir, name, version),
        enable_model_summary=False,
        default_root_dir=str(run_dir),
        plugins=[AtomicCheckpointIO()],  # checkpoints written atomically beside themselves (resume reads them)
        **_shared_kwargs(trainer_kwargs, log_every_n_steps=log_every_n_steps),
        **kw,
    )


def command_for(cfg: PolicyTrainConfig) -> str:
    """`COMMAND` plus ``policy.train.<key>=<value>`` for every value that differs from its default."""
    default = PolicyTrainConfig()
    overrides = []
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        if v != getattr(default, f.name):
            overrides.append(f"policy.train.{f.name}={str(v).lower() if isinstance(v, bool) else v}")
    return " ".join([COMMAND, *overrides])


def run_behaviour_cloning(
    cfg: PolicyTrainConfig, run_dir: Path, trainer_kwargs: dict | None = None
) -> tuple[BetaActorCritic, dict]:
    """Expert data, BC, then `dagger_rounds` of student-driven data + BC on everything so far.

    `trainer_kwargs`: the `trainer` group's keywords for each round's Trainer (see `_trainer`)."""
    from advrl.policy.bc import BehaviourCloning, RolloutDataset, collect_rollouts

    common = dict(action_repeat=cfg.action_repeat, renderer=cfg.renderer, frame_stack=cfg.frame_stack,
                  noise_hold=cfg.expert_noise_hold, workers=cfg.workers)  # fmt: skip
    module = BehaviourCloning(
        lr=cfg.bc_lr, weight_decay=cfg.bc_weight_decay, nll_coef=cfg.bc_nll_coef, mse_coef=cfg.bc_mse_coef,
        value_coef=cfg.bc_value_coef, action_eps=cfg.bc_action_eps, frame_stack=cfg.frame_stack,
    )  # fmt: skip
    info: dict = {"rounds": []}
    seed = cfg.expert_seed
    train_eps, val_eps = [], []
    for rnd in range(cfg.dagger_rounds + 1):
        n = cfg.expert_episodes if rnd == 0 else cfg.dagger_episodes
        t0 = time.perf_counter()
        eps = collect_rollouts(
            list(range(seed, seed + n)), noise_std=cfg.expert_noise_std,
            student=None if rnd == 0 else module.net, beta=1.0 if rnd == 0 else cfg.dagger_beta,
            desc=f"BC data round {rnd}", **common,
        )  # fmt: skip
        seed += n
        t_collect = time.perf_counter() - t0
        n_val = int(round(cfg.bc_val_fraction * len(eps)))
        val_eps += eps[:n_val]
        train_eps += eps[n_val:]
        train = RolloutDataset(train_eps, cfg.frame_stack, cfg.a2c_gamma, cfg.a2c_reward_scale)
        val = RolloutDataset(val_eps, cfg.frame_stack, cfg.a2c_gamma, cfg.a2c_reward_scale)
        rng = torch.Generator().manual_seed(cfg.seed + rnd)
        train_dl = DataLoader(train, batch_size=cfg.bc_batch_size, shuffle=True, generator=rng, num_workers=0)
        val_dl = DataLoader(val, batch_size=256, num_workers=0) if len(val) else None
        epochs = cfg.bc_epochs if rnd == 0 else cfg.dagger_epochs
        t1 = time.perf_counter()
        trainer = _trainer(
            run_dir, f"bc_round{rnd}", cfg.device, max_epochs=epochs, enable_checkpointing=False,
            trainer_kwargs=trainer_kwargs,
        )
        trainer.fit(module, train_dl, val_dl)
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
        quick = None
        if cfg.bc_round_eval_episodes:
            quick = evaluate_policy(module.net, range(90_000, 90_000 + cfg.bc_round_eval_episodes), cfg.action_repeat,
                                    cfg.renderer, "cpu", desc=f"check BC round {rnd}")["mean"]  # fmt: skip
            module.net.train()
        info["rounds"].append({
            "check_return_mean": quick,
            "round": rnd, "episodes": len(eps), "samples_total": len(train) + len(val),
            "data_returns_mean": float(np.mean([e.ret for e in eps])),
            "expert_fraction": float(np.mean([e.expert_fraction for e in eps])),
            "collect_s": round(t_collect, 1), "train_s": round(time.perf_counter() - t1, 1), "epochs": epochs,
            "metrics": metrics,
        })  # fmt: skip
    return module.net, info


def _a2c_module(cfg: PolicyTrainConfig):
    from advrl.policy.a2c import A2C

    return A2C(
        num_envs=cfg.a2c_num_envs, n_steps=cfg.a2c_n_steps, action_repeat=cfg.action_repeat,
        frame_stack=cfg.frame_stack, renderer=cfg.renderer, vector=cfg.a2c_vector, gamma=cfg.a2c_gamma,
        gae_lambda=cfg.a2c_gae_lambda, lr=cfg.a2c_lr, optimizer=cfg.a2c_optimizer, ent_coef=cfg.a2c_ent_coef,
        vf_coef=cfg.a2c_vf_coef, max_grad_norm=cfg.a2c_max_grad_norm, reward_scale=cfg.a2c_reward_scale,
        normalize_advantages=cfg.a2c_normalize_advantages, value_warmup_updates=cfg.a2c_value_warmup_updates,
        no_progress_patience=cfg.a2c_no_progress_patience, seed=cfg.seed,
    )  # fmt: skip


def run_a2c(
    cfg: PolicyTrainConfig, run_dir: Path, init: BetaActorCritic | None, resume: bool = False,
    trainer_kwargs: dict | None = None,
) -> tuple:
    """A2C for `cfg.a2c_updates` updates from `init`'s weights (None: from scratch).

    `trainer_kwargs`: the `trainer` group's keywords (see `_trainer`; log_every_n_steps defaults to
    1 here). Not its gradient_clip_val: A2C optimises manually and clips the gradient norm in its
    own step (`cfg.a2c_max_grad_norm`), and Lightning refuses a Trainer clip then; one given is
    left out with a warning."""
    from lightning.pytorch.callbacks import ModelCheckpoint

    trainer_kwargs = dict(trainer_kwargs or {})
    clip = trainer_kwargs.pop("gradient_clip_val", None)
    if clip:
        log.warning("trainer.gradient_clip_val=%s does not apply to A2C (manual optimisation): it clips the "
                    "gradient norm itself at policy.train.a2c_max_grad_norm=%s", clip, cfg.a2c_max_grad_norm)

    module = _a2c_module(cfg)
    if init is not None:
        module.load_policy_weights(init.state_dict())
    ckpt_dir = run_dir / "a2c_checkpoints"
    callbacks = []
    if cfg.a2c_checkpoint_every:
        callbacks.append(ModelCheckpoint(dirpath=str(ckpt_dir), every_n_train_steps=cfg.a2c_checkpoint_every,
                                         save_last=True, save_top_k=-1))  # fmt: skip
    last = ckpt_dir / "last.ckpt"
    ckpt_path = str(last) if resume and last.exists() else None
    if ckpt_path:
        check_resumable(last)
    # A resumed run logs into csv/a2c/resumeN and tb/a2c/resumeN (the CSV logger would erase the old file).
    version = ""
    if ckpt_path:
        version = f"resume{len(list((run_dir / 'csv' / 'a2c').glob('resume*'))) + 1}"
    budget = {"max_time": timedelta(minutes=cfg.a2c_max_minutes)} if cfg.a2c_max_minutes else {}
    trainer = _trainer(run_dir, "a2c", cfg.device, version, max_steps=cfg.a2c_updates, callbacks=callbacks, log_every_n_steps=1,
                       trainer_kwargs=trainer_kwargs, enable_checkpointing=bool(callbacks), **budget)  # fmt: skip
    t0 = time.perf_counter()
    trainer.fit(module, ckpt_path=ckpt_path, weights_only=True)  # the checkpoint holds tensors and plain types
    seconds = time.perf_counter() - t0
    write_episode_csv(run_dir / "a2c_episodes.csv", module.episode_returns, append=ckpt_path is not None)
    rets = [r for _, r in module.episode_returns]
    info = {
        "updates": int(trainer.global_step), "env_frames": int(module.env_frames), "seconds": round(seconds, 1),
        "episodes": len(rets), "last10_return_mean": float(np.mean(rets[-10:])) if rets else None,
        "resumed_from": ckpt_path, "metrics": {k: float(v) for k, v in trainer.callback_metrics.items()},
    }  # fmt: skip
    return module.net, info


def write_episode_csv(path: Path, rows, append: bool = False) -> None:
    """(env_frames, return) per finished training episode: the learning curve as plain CSV.

    `append`: keep the rows already in `path` (a resumed run adds its episodes after them).
    """
    old = path.read_text().splitlines()[1:] if append and path.exists() else []
    tmp = Path(f"{path}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["env_frames", "episode_return"])
        w.writerows(line.split(",") for line in old if line)
        w.writerows((int(a), round(float(b), 2)) for a, b in rows)
    os.replace(tmp, path)


def train_policy(
    cfg: PolicyTrainConfig, run_dir: str | os.PathLike, resume: bool = False, trainer_kwargs: dict | None = None
) -> dict:
    """Expert -> BC (+ DAgger) -> A2C, as configured; writes ``run_dir/policy_a2c.pt`` + manifest.

    Returns a summary dict (also written to ``run_dir/summary.json``): per-stage figures, the
    checkpoint path, the evaluation on ``eval_seed ... eval_seed + eval_episodes - 1``.
    `resume`: continue the A2C stage from ``run_dir/a2c_checkpoints/last.ckpt`` when it exists
    (the BC stage is then skipped if ``run_dir/bc_policy.pt`` exists).
    `trainer_kwargs`: the `trainer` group's keywords (`TrainerConfig.kwargs()`) for the BC rounds'
    and A2C's Trainers; None (or a None value) keeps each stage's own (see `_trainer`, `run_a2c`).
    """
    if isinstance(cfg, dict):
        cfg = PolicyTrainConfig.from_dict(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.torch_threads)
    L.seed_everything(cfg.seed, workers=True)
    device = ("cuda" if torch.cuda.is_available() else "cpu") if cfg.device == "auto" else cfg.device
    t_start = time.perf_counter()
    summary: dict = {"config": cfg.to_dict(), "command": command_for(cfg), "stages": {}}
    eval_seeds = list(range(cfg.eval_seed, cfg.eval_seed + cfg.eval_episodes))
    meta = {"action_repeat": cfg.action_repeat, "frame_stack": cfg.frame_stack, "renderer": cfg.renderer}

    net = None
    bc_ckpt = run_dir / "bc_policy.pt"
    if cfg.bc:
        if resume and bc_ckpt.exists():
            net = load_policy("a2c", bc_ckpt, "cpu", cfg.action_repeat, cfg.frame_stack)
            summary["stages"]["bc"] = {"resumed_from": str(bc_ckpt)}
        else:
            t0 = time.perf_counter()
            net, info = run_behaviour_cloning(cfg, run_dir, trainer_kwargs)
            info["seconds"] = round(time.perf_counter() - t0, 1)
            save_policy_checkpoint(
                bc_ckpt, net, {**meta, "stage": "bc"}, config=cfg.to_dict(), command=summary["command"]
            )
            if cfg.eval_episodes:
                info["evaluation"] = evaluate_policy(
                    net, eval_seeds, cfg.action_repeat, cfg.renderer, device, desc="eval BC"
                )
                update_manifest(bc_ckpt, evaluation=info["evaluation"])
            summary["stages"]["bc"] = info
        write_json_atomic(run_dir / "summary.json", summary)

    if cfg.a2c:
        init = None
        if cfg.a2c_init == "bc":
            init = net
        elif cfg.a2c_init != "scratch":
            init = load_policy("a2c", cfg.a2c_init, "cpu", cfg.action_repeat, cfg.frame_stack)
        net, info = run_a2c(cfg, run_dir, init, resume=resume, trainer_kwargs=trainer_kwargs)
        summary["stages"]["a2c"] = info
        write_json_atomic(run_dir / "summary.json", summary)

    train_seconds = time.perf_counter() - t_start
    stages = [s for s in ("bc", "a2c") if getattr(cfg, s)]
    final = run_dir / "policy_a2c.pt"
    save_policy_checkpoint(
        final, net.cpu(), {**meta, "stages": stages, "train_seconds": round(train_seconds, 1)},
        config=cfg.to_dict(), command=summary["command"],
    )  # fmt: skip
    if cfg.eval_episodes:
        ev = evaluate_policy(net, eval_seeds, cfg.action_repeat, cfg.renderer, device, desc="eval final")
        update_manifest(final, evaluation=ev)
        summary["evaluation"] = ev
    summary.update(checkpoint=str(final), train_seconds=round(train_seconds, 1),
                   total_seconds=round(time.perf_counter() - t_start, 1))  # fmt: skip
    write_json_atomic(run_dir / "summary.json", summary)
    return summary


def export_checkpoint(src: str | os.PathLike, dst: str | os.PathLike, **manifest_fields) -> dict:
    """Copy a checkpoint and its manifest to `dst` (atomically), updating the manifest's file name."""
    src, dst = Path(src), Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)
    manifest = json.loads(src.with_suffix(".json").read_text())
    manifest.update(file=dst.name, **manifest_fields)
    write_json_atomic(dst.with_suffix(".json"), manifest)
    # Check the copy against its manifest.
    load_policy("a2c", dst)
    return manifest


__all__ = [
    "CheckpointError", "PolicyTrainConfig", "evaluate_expert", "evaluate_policy", "export_checkpoint",
    "make_eval_env", "train_policy",
]  # fmt: skip
