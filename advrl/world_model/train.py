"""Train and evaluate the attacker's world model: the VAE, then the MD-RNN on its latents, then g.

Plain functions for the Hydra tasks:

- ``train_world_model(cfg, data_dir, out_dir) -> dict``: verifies the data set, trains the VAE
  (frames), encodes every shard to latents (``out_dir/latents``), trains the MD-RNN (windows of
  latents), trains g (windows of car states and actions), evaluates all three on the held-out
  seeds and writes the checkpoint ``out_dir/world_model`` (see `checkpoint`). Each stage is a
  Lightning fit with ModelCheckpoint (best on the held-out loss, weights only), EarlyStopping,
  LearningRateMonitor and a TensorBoard logger under ``out_dir/tb/<stage>`` (a sweep's job:
  ``out_dir/tb/<its swept values>/<stage>``); the best weights are reloaded
  (``torch.load(weights_only=True)``) before the next stage.

Resume (``resume=True``): a finished stage is reused from ``out_dir/stages/<stage>.pt``; an
unfinished one continues from its Lightning checkpoint ``out_dir/lightning/<stage>/last.ckpt``
(written at every epoch end: weights, optimiser, loops, callbacks) with ``trainer.fit(...,
ckpt_path=...)``. What Lightning does not checkpoint is saved beside it, so that a resumed run
ends with the same weights as an uninterrupted one (on CPU; tested with SIGKILL): the RNG states
(torch, numpy, python) at each epoch end and at each stage end, and the training stream's epoch
counter (its shuffling order is a function of it).
- ``evaluate_world_model(models, data_dir, seeds=None) -> dict``: the held-out figures and their
  targets (see `evaluate_world_model`).
- ``train_dynamics(cfg, data_dir, out_dir, vae_from) -> dict``: g alone, with another checkpoint's
  VAE and no MD-RNN (a world model for the state objective at a new action repeat), and
  ``evaluate_dynamics`` its held-out errors at several horizons.
"""

from __future__ import annotations

import logging
import math
import os
import random
import sys
import time
from collections.abc import Callable
from pathlib import Path

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback, EarlyStopping, LearningRateMonitor, ModelCheckpoint, Timer
from torch.utils.data import DataLoader, Dataset

from advrl.io import ArtifactError, atomic_write_json, atomic_write_with, read_json, sha256_file
from advrl.io.checkpoint_io import AtomicCheckpointIO, check_resumable
from advrl.utils.tensorboard import training_logger
from advrl.world_model.checkpoint import load_world_model, save_world_model
from advrl.world_model.config import WorldModelConfig
from advrl.world_model.data import (
    LATENT_FORMAT,
    MANIFEST,
    DatasetIndex,
    ShardInfo,
    WorldModelDataModule,
    load_shard,
    open_dataset,
    write_shard,
)
from advrl.world_model.dynamics import CarDynamics, DynamicsModule, heading_deg, rollout_errors
from advrl.world_model.mdrnn import MDRNN, MDRNNModule
from advrl.world_model.predictor import WorldModel
from advrl.world_model.vae import VAE, VAEModule

log = logging.getLogger(__name__)

VAL_BATCH = 4096  # g's held-out windows per batch (evaluation only: as many as fit at once)
TARGETS = {
    "one_step_improvement": 0.20,
    "open_loop_improvement_k10": 0.20,
    "open_loop_improvement_k25": 0.20,
    "action_sensitivity": 0.80,
    "dynamics_median_position_error_25": 2.0,
}


# --- Lightning plumbing ----------------------------------------------------------------------
def rng_state() -> dict:
    """The global RNG states (torch, CUDA when present, numpy, python) as types that
    ``torch.load(weights_only=True)`` accepts."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    state = {"torch": torch.get_rng_state(),
             "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
             "python": {"version": version, "internal": list(internal), "gauss_next": gauss_next}}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss_next"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class ExactResume(Callback):
    """What a Lightning checkpoint lacks for an exact continuation, saved in it and restored.

    The global RNG states at the moment of the checkpoint (the VAE samples its latents with
    torch's RNG; DataLoaders draw their base seed from it) and the epoch counter of the training
    stream (`ShardStream` / `_Batches` shuffle by ``(seed, epoch)``, and a resumed fit builds a new
    stream that would start at epoch 0). The RNG is restored with the checkpoint, before the
    resumed fit builds its first DataLoader iterator (as the uninterrupted fit built the next
    epoch's after saving); the stream's epoch at ``on_train_start``, once the stream exists and
    before its first batch is drawn. Tested: killed mid-stage and resumed = uninterrupted, bit for bit.
    """

    KEY = "advrl_exact_resume"

    def __init__(self):
        self._pending: dict | None = None

    @staticmethod
    def _train_stream(trainer: L.Trainer):
        dl = trainer.train_dataloader
        ds = getattr(dl, "dataset", None)
        return ds if hasattr(ds, "_epoch") else None

    def on_save_checkpoint(self, trainer, pl_module, checkpoint: dict) -> None:
        stream = self._train_stream(trainer)
        checkpoint[self.KEY] = {"rng": rng_state(), "stream_epoch": None if stream is None else int(stream._epoch)}

    def on_load_checkpoint(self, trainer, pl_module, checkpoint: dict) -> None:
        self._pending = checkpoint.get(self.KEY)
        if self._pending is None:
            log.warning("the checkpoint has no RNG state (made by an older advrl): the resumed stage "
                        "will not match an uninterrupted run exactly")
            return
        # Now, while the checkpoint is restored: before the resumed fit builds its first DataLoader
        # iterator (which draws a base seed from torch's RNG), as the uninterrupted fit did after saving.
        set_rng_state(self._pending["rng"])

    def on_train_start(self, trainer, pl_module) -> None:
        if self._pending is None:
            return
        # The new training stream starts at the saved epoch (it is read when the first batch is drawn).
        stream = self._train_stream(trainer)
        if stream is not None and self._pending["stream_epoch"] is not None:
            stream._epoch = int(self._pending["stream_epoch"])
        self._pending = None
        # A checkpoint of the epoch that stopped the fit: stop again (`trainer.should_stop` is not saved).
        for cb in trainer.callbacks:
            if isinstance(cb, EarlyStopping) and cb.wait_count >= cb.patience:
                trainer.should_stop = True
            elif isinstance(cb, Timer) and (cb.time_remaining() or 0.0) <= 0.0:
                trainer.should_stop = True


def _shared_kwargs(trainer_kwargs: dict | None, **stage) -> dict:
    """The stage's own values of the shared Trainer keywords, overridden by the `trainer` group's
    (`trainer_kwargs`) where those are not None."""
    return {**stage, **{k: v for k, v in (trainer_kwargs or {}).items() if v is not None}}


def _trainer(out_dir: Path, name: str, max_epochs: int, max_minutes: float, patience: int, monitor: str,
             accelerator: str, limit_val_batches: int | float = 1.0, trainer_kwargs: dict | None = None,
             gradient_clip_val: float | None = None, **kw) -> tuple[L.Trainer, ModelCheckpoint]:
    """The stage's Trainer. `trainer_kwargs`: the `trainer` group's keywords (log_every_n_steps,
    gradient_clip_val, enable_progress_bar, deterministic); a None value keeps the stage's own
    (10 steps, `gradient_clip_val`, the bar shown, deterministic). `kw`: more Trainer keywords
    (they win over both)."""
    ckpt_dir = out_dir / "lightning" / name
    ckpt = ModelCheckpoint(dirpath=ckpt_dir, filename="best", monitor=monitor, mode="min",
                           save_top_k=1, save_weights_only=True, enable_version_counter=False)
    # The full state at every epoch end, after `ckpt` has recorded the epoch's best: what a resume
    # continues from. (Not `save_last=True`: Lightning writes "last" only when another file was saved.)
    last = ModelCheckpoint(dirpath=ckpt_dir, filename="last", monitor=None, save_top_k=1,
                           enable_version_counter=False)
    callbacks = [EarlyStopping(monitor=monitor, patience=patience, mode="min", check_on_train_epoch_end=False),
                 LearningRateMonitor(logging_interval="epoch"), ExactResume(), ckpt, last]
    shared = _shared_kwargs(trainer_kwargs, log_every_n_steps=10, gradient_clip_val=gradient_clip_val,
                            enable_progress_bar=True, deterministic=True)
    trainer = L.Trainer(
        max_epochs=max_epochs, max_time={"minutes": max_minutes}, accelerator=accelerator, devices=1,
        callbacks=callbacks, logger=training_logger(out_dir, name),
        plugins=[AtomicCheckpointIO()], limit_val_batches=limit_val_batches,
        enable_model_summary=False, num_sanity_val_steps=0, **{**shared, **kw})
    return trainer, ckpt


def last_checkpoint(out_dir: Path, name: str) -> Path:
    """The stage's Lightning checkpoint of its last finished epoch (what `resume` continues from)."""
    return Path(out_dir) / "lightning" / name / "last.ckpt"


def _fit(trainer: L.Trainer, module: L.LightningModule, out_dir: Path, name: str, resume: bool, *args,
         **kwargs) -> str | None:
    """`trainer.fit`, from the stage's last checkpoint when resuming and there is one; returns its path."""
    last = last_checkpoint(out_dir, name)
    ckpt_path = str(last) if resume and last.is_file() else None
    if ckpt_path:
        check_resumable(last)
        log.info("resuming the %s stage from %s", name, ckpt_path)
    trainer.fit(module, *args, ckpt_path=ckpt_path, weights_only=True, **kwargs)
    return ckpt_path


def _restore_best(module: L.LightningModule, ckpt: ModelCheckpoint) -> None:
    path = ckpt.best_model_path
    if not path or not Path(path).is_file():
        log.warning("no best checkpoint for %s: keeping the last weights", type(module).__name__)
        return
    sd = torch.load(path, map_location="cpu", weights_only=True)["state_dict"]
    module.load_state_dict(sd)


def _stage_path(out_dir: Path, name: str) -> Path:
    return out_dir / "stages" / f"{name}.pt"


def _save_stage(out_dir: Path, name: str, module: torch.nn.Module) -> None:
    sd = {k: v.detach().cpu() for k, v in module.state_dict().items()}
    atomic_write_with(_stage_path(out_dir, name), lambda f: torch.save(sd, f))


def _load_stage(out_dir: Path, name: str, module: torch.nn.Module) -> bool:
    p = _stage_path(out_dir, name)
    if not p.is_file():
        return False
    module.load_state_dict(torch.load(p, map_location="cpu", weights_only=True))
    return True


def _rng_path(out_dir: Path, name: str) -> Path:
    return out_dir / "stages" / f"{name}.rng.pt"


def _save_stage_rng(out_dir: Path, name: str) -> None:
    """The RNG states at the end of a stage: a resume that reuses the stage continues from them."""
    state = rng_state()
    atomic_write_with(_rng_path(out_dir, name), lambda f: torch.save(state, f))


def _load_stage_rng(out_dir: Path, name: str) -> None:
    p = _rng_path(out_dir, name)
    if p.is_file():
        set_rng_state(torch.load(p, map_location="cpu", weights_only=True))
    else:
        log.warning("%s is missing: the stages after %s will not match an uninterrupted run exactly", p, name)


def _reuse_or_fit(out_dir: Path, name: str, model: torch.nn.Module, resume: bool, fit: Callable[[], dict],
                  keep_rng: bool = True) -> dict:
    """A stage's summary: reused from ``out_dir/stages`` when resuming and it finished there (its
    weights, and with `keep_rng` the RNG states it ended with), else `fit` run and its weights (and
    RNG states) saved there."""
    if resume and _load_stage(out_dir, name, model):
        if keep_rng:
            _load_stage_rng(out_dir, name)
        return {"reused": str(_stage_path(out_dir, name))}
    result = fit()
    _save_stage(out_dir, name, model)
    if keep_rng:
        _save_stage_rng(out_dir, name)
    return result


# --- stages ------------------------------------------------------------------------------------
def build_models(cfg: WorldModelConfig) -> tuple[VAE, MDRNN, CarDynamics]:
    m, d = cfg.mdrnn, cfg.dynamics
    vae = VAE(cfg.latent, cfg.resolution, cfg.vae.channels)
    mdrnn = MDRNN(cfg.latent, 3, m.hidden, m.gaussians, m.mixture, m.predict, m.log_sigma_min, m.log_sigma_max)
    dyn = CarDynamics(d.hidden, d.layers, cfg.action_repeat)
    return vae, mdrnn, dyn


def _fit_stage(cfg: WorldModelConfig, name: str, module: L.LightningModule, model: torch.nn.Module, out_dir: Path,
               resume: bool, trainer_kwargs: dict | None, trainer_kw: dict, *fit_args,
               limit_val_batches: int | float = 1.0, gradient_clip_val: float | None = None, **fit_kwargs) -> dict:
    """One stage's Lightning fit (`_trainer` with the stage's ``cfg.<name>`` limits, `_fit`), its best
    weights restored into `model`, left on the CPU in eval mode. Returns {"seconds", "epochs",
    "steps", "best_val_loss", "resumed_from"}."""
    stage = getattr(cfg, name)
    trainer, ckpt = _trainer(out_dir, name, stage.max_epochs, stage.max_minutes, stage.patience, "val/loss",
                             cfg.device, limit_val_batches, trainer_kwargs, gradient_clip_val=gradient_clip_val,
                             **trainer_kw)
    t0 = time.perf_counter()
    resumed = _fit(trainer, module, out_dir, name, resume, *fit_args, **fit_kwargs)
    _restore_best(module, ckpt)
    model.cpu().eval()
    return {"seconds": round(time.perf_counter() - t0, 1), "epochs": trainer.current_epoch,
            "steps": trainer.global_step, "best_val_loss": _f(ckpt.best_model_score), "resumed_from": resumed}


def fit_vae(cfg: WorldModelConfig, index: DatasetIndex, out_dir: Path, vae: VAE, resume: bool = False,
            trainer_kwargs: dict | None = None, **trainer_kw) -> dict:
    v, dc = cfg.vae, cfg.data
    dm = WorldModelDataModule(None, index=index, mode="frames", batch_size=v.batch_size,
                              val_fraction=dc.val_fraction, val_seeds=dc.val_seeds, shard_cache=dc.shard_cache,
                              num_workers=dc.num_workers, seed=cfg.seed)
    module = VAEModule(vae, v.lr, v.beta, v.kl_free_bits, v.beta_warmup_steps)
    return _fit_stage(cfg, "vae", module, vae, out_dir, resume, trainer_kwargs, trainer_kw,
                      limit_val_batches=dc.limit_val_batches, datamodule=dm)


@torch.no_grad()
def encode_latents(vae: VAE, index: DatasetIndex, latent_dir: Path, batch: int = 512) -> dict:
    """Posterior means and log-variances of every shard's frames -> ``latent_dir/<shard>.npz``."""
    vae.eval()
    latent_dir.mkdir(parents=True, exist_ok=True)
    vae_digest = _state_digest(vae)
    entries = []
    for s in index.shards:
        frames = torch.from_numpy(load_shard(s.path, ("frames",))["frames"])
        mus, lvs = [], []
        for i in range(0, len(frames), batch):
            mu, lv = vae.encode(frames[i:i + batch])
            mus.append(mu)
            lvs.append(lv)
        p = latent_dir / s.path.name
        write_shard(p, {"mu": torch.cat(mus).numpy().astype(np.float32), "logvar": torch.cat(lvs).numpy().astype(np.float32)})
        entries.append({"file": p.name, "n": s.n, "sha256": sha256_file(p)})
    m = {"format": LATENT_FORMAT, "latent": vae.latent, "vae_state_sha256": vae_digest, "shards": entries}
    atomic_write_json(latent_dir / MANIFEST, m)
    return m


def _state_digest(module: torch.nn.Module) -> str:
    import hashlib

    h = hashlib.sha256()
    for k, v in module.state_dict().items():
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def fit_mdrnn(cfg: WorldModelConfig, index: DatasetIndex, out_dir: Path, mdrnn: MDRNN, vae: VAE,
              latent_dir: Path, resume: bool = False, trainer_kwargs: dict | None = None, **trainer_kw) -> dict:
    m, dc = cfg.mdrnn, cfg.data
    dm = WorldModelDataModule(None, index=index, mode="sequences", batch_size=m.batch_size, seq_len=m.seq_len,
                              seq_stride=m.seq_stride, val_fraction=dc.val_fraction, val_seeds=dc.val_seeds,
                              shard_cache=dc.shard_cache, num_workers=dc.num_workers, latent_dir=latent_dir,
                              seed=cfg.seed)
    module = MDRNNModule(mdrnn, m.lr, m.latent_input, vae=vae, rollout_horizon=m.rollout_horizon,
                         rollout_weight=m.rollout_weight)
    return _fit_stage(cfg, "mdrnn", module, mdrnn, out_dir, resume, trainer_kwargs, trainer_kw,
                      limit_val_batches=dc.limit_val_batches, gradient_clip_val=1.0, datamodule=dm)


class StateWindows(Dataset):
    """Windows {"states": (T+1, 8), "actions": (T, 3)} of every `stride`-th start, held in memory."""

    def __init__(self, shards: list[ShardInfo], horizon: int, stride: int = 1):
        states, actions = [], []
        for s in shards:
            a = load_shard(s.path, ("states", "actions"))
            n = s.n
            for j in range(0, n - 1 - horizon + 1, stride):
                states.append(a["states"][j:j + horizon + 1])
                actions.append(a["actions"][j:j + horizon])
        if not states:
            raise ArtifactError(f"no rollout is longer than the dynamics horizon {horizon} + 1")
        self.states = torch.from_numpy(np.stack(states)).double()
        self.actions = torch.from_numpy(np.stack(actions)).double()

    def __len__(self) -> int:
        return len(self.states)

    def __getitem__(self, i):
        return {"states": self.states[i], "actions": self.actions[i]}

    def batches(self, batch_size: int, shuffle: bool, seed: int = 0) -> DataLoader:
        """A loader of whole batches sliced from the tensors (no per-sample collation)."""
        return DataLoader(_Batches(self, batch_size, shuffle, seed), batch_size=None)


class _Batches(torch.utils.data.IterableDataset):
    def __init__(self, windows: StateWindows, batch_size: int, shuffle: bool, seed: int):
        self.w, self.batch_size, self.shuffle, self.seed, self._epoch = windows, batch_size, shuffle, seed, 0

    def __len__(self) -> int:
        return math.ceil(len(self.w) / self.batch_size)

    def __iter__(self):
        n = len(self.w)
        rng = torch.Generator().manual_seed(self.seed + self._epoch)
        self._epoch += 1
        order = torch.randperm(n, generator=rng) if self.shuffle else torch.arange(n)
        for i in range(0, n, self.batch_size):
            j = order[i:i + self.batch_size]
            yield {"states": self.w.states[j], "actions": self.w.actions[j]}


def _transitions(shards: list[ShardInfo]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    S, A, S1 = [], [], []
    for s in shards:
        a = load_shard(s.path, ("states", "actions"))
        S.append(a["states"][:-1])
        A.append(a["actions"][:-1])
        S1.append(a["states"][1:])
    cat = lambda xs: torch.from_numpy(np.concatenate(xs)).double()  # noqa: E731
    return cat(S), cat(A), cat(S1)


def fit_dynamics(cfg: WorldModelConfig, index: DatasetIndex, out_dir: Path, dyn: CarDynamics, resume: bool = False,
                 trainer_kwargs: dict | None = None, **trainer_kw) -> dict:
    d, dc = cfg.dynamics, cfg.data
    train, val = index.split(dc.val_fraction, dc.val_seeds)
    dyn.fit_normalisation(*_transitions(train))
    tr = StateWindows(train, d.horizon, 1)
    va = StateWindows(val or train[:1], d.horizon, max(1, d.horizon // 2))
    module = DynamicsModule(dyn, d.lr)
    return _fit_stage(cfg, "dynamics", module, dyn, out_dir, resume, trainer_kwargs, trainer_kw,
                      tr.batches(d.batch_size, True, cfg.seed), va.batches(VAL_BATCH, False), gradient_clip_val=1.0)


def _f(x) -> float | None:
    return None if x is None else float(x)


def train_world_model(cfg: WorldModelConfig, data_dir: str | os.PathLike, out_dir: str | os.PathLike,
                      command: str | None = None, resume: bool = False, evaluate: bool = True,
                      trainer_kwargs: dict | None = None, **trainer_kw) -> dict:
    """VAE, then MD-RNN on the VAE's latents, then g; evaluate on held-out seeds; write the checkpoint.

    `resume`: reuse stages already finished in ``out_dir/stages`` (their weights) instead of
    retraining them, and continue an unfinished stage from its last epoch's Lightning checkpoint
    (``out_dir/lightning/<stage>/last.ckpt``); the result is the uninterrupted run's.
    `trainer_kwargs`: the `trainer` group's keywords for every stage's `lightning.Trainer`
    (`TrainerConfig.kwargs()`; a None value, or None for all, keeps each stage's own: see `_trainer`).
    Extra keyword arguments also go to every `lightning.Trainer` (e.g. ``max_steps=5`` in tests).
    Returns {"checkpoint", "stages", "metrics", "seconds"}.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    index = open_dataset(data_dir, cfg.frame_size, cfg.action_repeat)  # verifies before any training
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    vae, mdrnn, dyn = build_models(cfg)
    t_all = time.perf_counter()
    stages = {}
    stages["vae"] = _reuse_or_fit(out, "vae", vae, resume, lambda: fit_vae(
        cfg, index, out, vae, resume=resume, trainer_kwargs=trainer_kwargs, **trainer_kw))
    vae.eval()
    for p in vae.parameters():
        p.requires_grad_(False)
    latent_dir = out / "latents"
    t0 = time.perf_counter()
    reuse_latents = False
    if resume and (latent_dir / MANIFEST).is_file():
        lm = read_json(latent_dir / MANIFEST)
        reuse_latents = lm.get("vae_state_sha256") == _state_digest(vae) and len(lm["shards"]) == len(index.shards)
    if not reuse_latents:
        encode_latents(vae, index, latent_dir)
    stages["encode"] = {"seconds": round(time.perf_counter() - t0, 1), "reused": reuse_latents}
    stages["mdrnn"] = _reuse_or_fit(out, "mdrnn", mdrnn, resume, lambda: fit_mdrnn(
        cfg, index, out, mdrnn, vae, latent_dir, resume=resume, trainer_kwargs=trainer_kwargs, **trainer_kw))
    # the last stage: nothing after it draws random numbers, so its RNG state is not kept
    stages["dynamics"] = _reuse_or_fit(out, "dynamics", dyn, resume, lambda: fit_dynamics(
        cfg, index, out, dyn, resume=resume, trainer_kwargs=trainer_kwargs, **trainer_kw), keep_rng=False)
    for p in vae.parameters():
        p.requires_grad_(True)
    wm = WorldModel(vae, mdrnn, dyn).eval()
    metrics = {}
    if evaluate:
        t0 = time.perf_counter()
        _, val = index.split(cfg.data.val_fraction, cfg.data.val_seeds)
        metrics = evaluate_world_model(wm, index, seeds=[s.seed for s in val] or None, cfg=cfg)
        stages["evaluate"] = {"seconds": round(time.perf_counter() - t0, 1)}
    seconds = round(time.perf_counter() - t_all, 1)
    _, val = index.split(cfg.data.val_fraction, cfg.data.val_seeds)
    mpath = save_world_model(
        out / "world_model", vae, mdrnn, dyn, cfg.frame_size, cfg.action_repeat,
        renderer=index.manifest.get("renderer"), config=cfg.to_dict(), validation=metrics,
        command=command or " ".join(sys.argv),
        extra={"data": {"dir": str(index.root), "manifest_sha256": sha256_file(index.root / MANIFEST),
                        "frames": index.manifest.get("frames"), "rollouts": len(index.shards),
                        "held_out_seeds": [s.seed for s in val]},
               "training": {"stages": stages, "seconds": seconds}})
    result = {"checkpoint": str(mpath.parent), "stages": stages, "metrics": metrics, "seconds": seconds}
    atomic_write_json(out / "train_world_model.json", result)
    return result


# --- evaluation -----------------------------------------------------------------------------
def _mse(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-frame mean squared error over the last two dims."""
    return (a - b).pow(2).flatten(-2).mean(-1)


@torch.no_grad()
def evaluate_world_model(models: WorldModel | str | os.PathLike, data: DatasetIndex | str | os.PathLike,
                         seeds: list[int] | None = None, cfg: WorldModelConfig | None = None,
                         max_rollouts: int | None = None) -> dict:
    """Held-out figures of the world model, each against its target (``targets``).

    - vae_mse: per-pixel MSE of the VAE's reconstruction (posterior mean) at its resolution.
    - mdrnn_nll: teacher-forced mixture NLL of the next latent, nats per latent dimension.
    - one_step: decoded mixture-mean prediction of frame t+1 vs the real frame t+1, against the
      VAE reconstruction of frame t used as the guess (target: >= 20% lower MSE).
    - open_loop[k]: from a real frame after `context` teacher-forced decisions, k decisions
      imagined with the true actions (own latents fed back) vs the real frame t+k, against
      copying the start frame (both the real start frame and its VAE reconstruction are
      reported; `improvement` is the smaller of the two; target >= 20% at k = 10, 25).
    - action_sensitivity: after k = `sensitivity_k` imagined decisions, the true-action rollout
      is closer (MSE) to the real frame than the rollout with the steering negated, in what
      fraction of the windows whose |mean true steering| >= `steer_threshold` (target >= 80%).
    - dynamics: g open loop over `dynamics_horizon` decisions with the true actions from the
      true state: median / p90 position error (world units), median heading error (degrees);
      target median <= 2.0 at 25 decisions.

    `models`: a WorldModel or a checkpoint directory; `data`: a data directory or an opened index;
    `seeds`: the held-out seeds (default: the config's held-out split).
    """
    cfg = cfg or WorldModelConfig()
    e = cfg.eval
    if not isinstance(models, WorldModel):
        models, _ = load_world_model(models, cfg.frame_size, cfg.latent, cfg.action_repeat)
    wm = models.eval()
    dev = wm.device
    index = data if isinstance(data, DatasetIndex) else open_dataset(data, cfg.frame_size, cfg.action_repeat)
    shards = index.select(seeds) if seeds else index.split(cfg.data.val_fraction, cfg.data.val_seeds)[1]
    if not shards:
        raise ArtifactError(f"{index.root / MANIFEST}: no held-out rollouts to evaluate on (seeds={seeds})")
    if max_rollouts:
        shards = shards[:max_rollouts]
    horizons = sorted(set(e.horizons))
    kmax = max(horizons + [e.sensitivity_k])
    acc = {k: [] for k in ("vae", "nll", "nll_ctx", "one_model", "one_copy")}
    ol = {k: {"model": [], "copy_real": [], "copy_recon": []} for k in horizons}
    sens_true, sens_neg, sens_steer = [], [], []
    g_pos, g_head = [], []
    n_windows = 0
    for s in shards:
        arr = load_shard(s.path, ("frames", "actions", "states"))
        n = s.n
        frames = torch.from_numpy(arr["frames"])
        actions = torch.from_numpy(arr["actions"]).to(dev)
        states = torch.from_numpy(arr["states"]).double()
        real = torch.cat([wm.to_model(frames[i:i + 512]) for i in range(0, n, 512)])
        z = torch.cat([wm.encode(frames[i:i + 512]) for i in range(0, n, 512)])
        recon = torch.cat([wm.decode(z[i:i + 512]) for i in range(0, n, 512)])
        acc["vae"].append(_mse(recon, real))
        # teacher forced, step by step (keeping every LSTM state for the windows below)
        hidden = wm.initial_state(1)
        hs, cs, preds, nlls = [], [], [], []
        for t in range(n - 1):
            hs.append(hidden[0])
            cs.append(hidden[1])
            p = wm.mdrnn.step(z[t:t + 1], actions[t:t + 1], hidden)
            hidden = p["hidden"]
            nlls.append(wm.mdrnn.nll(p, z[t + 1:t + 2]))
            preds.append(wm.mdrnn.predict_mean(p, wm.mode))
        nll = torch.cat(nlls)
        pred_frames = wm.decode(torch.cat(preds))  # prediction of frame t+1, t = 0..n-2
        c0 = min(e.context, n - 2)
        acc["nll"].append(nll)
        acc["nll_ctx"].append(nll[c0:])
        acc["one_model"].append(_mse(pred_frames[c0:], real[c0 + 1:]))
        acc["one_copy"].append(_mse(recon[c0:n - 1], real[c0 + 1:]))
        # open-loop windows
        last = n - 1 - kmax
        if last >= e.context:
            starts = np.unique(np.linspace(e.context, last, e.windows_per_rollout).round().astype(int))
            st = torch.as_tensor(starts)
            h0 = (torch.cat([hs[i] for i in starts]), torch.cat([cs[i] for i in starts]))
            a_win = torch.stack([actions[i:i + kmax] for i in starts])
            imag, _ = wm.imagine(z[st], None, a_win, hidden=h0)
            for k in horizons:
                target = real[st + k]
                ol[k]["model"].append(_mse(imag[:, k - 1], target))
                ol[k]["copy_real"].append(_mse(real[st], target))
                ol[k]["copy_recon"].append(_mse(recon[st], target))
            ks = e.sensitivity_k
            a_neg = a_win[:, :ks].clone()
            a_neg[..., 0] = -a_neg[..., 0]
            imag_neg, _ = wm.imagine(z[st], None, a_neg, hidden=h0)
            target = real[st + ks]
            sens_true.append(_mse(imag[:, ks - 1], target))
            sens_neg.append(_mse(imag_neg[:, ks - 1], target))
            sens_steer.append(a_win[:, :ks, 0].mean(1).abs())
            n_windows += len(starts)
        # g, open loop
        if wm.dynamics is not None:
            errors = _g_errors(wm.dynamics, states, actions, e.dynamics_horizon)
            if errors is not None:
                g_pos.append(errors[0])
                g_head.append(errors[1])
    cat = lambda xs: torch.cat(xs).double().cpu() if xs else torch.zeros(0, dtype=torch.float64)  # noqa: E731
    out: dict = {"rollouts": len(shards), "seeds": [s.seed for s in shards], "resolution": wm.resolution}
    out["vae_mse"] = cat(acc["vae"]).mean().item()
    out["mdrnn_nll"] = cat(acc["nll"]).mean().item()
    out["mdrnn_nll_after_context"] = cat(acc["nll_ctx"]).mean().item()
    om, oc = cat(acc["one_model"]).mean().item(), cat(acc["one_copy"]).mean().item()
    out["one_step"] = {"model_mse": om, "copy_recon_mse": oc, "improvement": 1.0 - om / oc if oc > 0 else None,
                       "frames": int(cat(acc["one_model"]).numel())}
    out["open_loop"] = {}
    for k in horizons:
        m, cr, cc = (cat(ol[k][x]).mean().item() if ol[k][x] else math.nan for x in ("model", "copy_real", "copy_recon"))
        imp_r, imp_c = 1.0 - m / cr, 1.0 - m / cc
        out["open_loop"][f"k{k}"] = {"model_mse": m, "copy_real_mse": cr, "copy_recon_mse": cc,
                                     "improvement_vs_real": imp_r, "improvement_vs_recon": imp_c,
                                     "improvement": min(imp_r, imp_c), "windows": n_windows}
    st, sn, ss = cat(sens_true), cat(sens_neg), cat(sens_steer)
    mask = ss >= e.steer_threshold
    out["action_sensitivity"] = {
        "k": e.sensitivity_k, "steer_threshold": e.steer_threshold, "windows": int(mask.sum()),
        "windows_all": int(ss.numel()),
        "fraction_true_closer": (st[mask] < sn[mask]).double().mean().item() if mask.any() else None,
        "fraction_true_closer_all_windows": (st < sn).double().mean().item() if st.numel() else None,
        "mean_mse_true": st[mask].mean().item() if mask.any() else None,
        "mean_mse_negated": sn[mask].mean().item() if mask.any() else None,
    }
    if g_pos:
        out["dynamics"] = _g_summary(e.dynamics_horizon, cat(g_pos), cat(g_head))
    out["targets"] = _targets(out)
    return out


G_WINDOW_STRIDE = 5  # g's held-out windows start every this many decisions of a rollout


def _g_errors(dyn: torch.nn.Module, states: torch.Tensor, actions: torch.Tensor, horizon: int
              ) -> tuple[torch.Tensor, torch.Tensor] | None:
    """g open loop over `horizon` decisions from the true state with the true actions, one window
    every `G_WINDOW_STRIDE` decisions of a rollout's states (N, 8) and actions (N, 3): the position
    (world units) and |heading| (rad) errors after the last decision, each (windows,); None when
    the rollout is shorter than one window."""
    n = states.shape[0]
    gs = list(range(0, n - 1 - horizon + 1, G_WINDOW_STRIDE))
    if not gs:
        return None
    dev = next(dyn.parameters()).device
    s0 = states[gs].to(dev)
    a_g = torch.stack([actions[i:i + horizon] for i in gs]).to(dev)
    pred = dyn.rollout(s0, a_g)
    true = torch.stack([states[i + 1:i + horizon + 1] for i in gs]).to(pred)
    err = rollout_errors(pred, true)
    return err["position"][:, -1].cpu(), err["heading"][:, -1].cpu()


def _g_summary(horizon: int, pos: torch.Tensor, head: torch.Tensor) -> dict:
    return {"horizon": horizon, "windows": int(pos.numel()),
            "median_position_error": pos.median().item(),
            "p90_position_error": pos.quantile(0.9).item(),
            "mean_position_error": pos.mean().item(),
            "median_heading_error_deg": heading_deg(head.median().item()),
            "p90_heading_error_deg": heading_deg(head.quantile(0.9).item())}


@torch.no_grad()
def evaluate_dynamics(dyn: torch.nn.Module, data: DatasetIndex | str | os.PathLike, seeds: list[int],
                      horizons: list[int], frame_size: int = 96, action_repeat: int | None = None) -> dict:
    """g's held-out figures as `evaluate_world_model` computes them (its ``dynamics`` block), at
    each of `horizons` decisions: {"k<H>": {"horizon", "windows", median / p90 / mean position
    error (world units), median / p90 heading error (degrees), "seconds": H * g's action repeat
    / 50}}. `data`: a data directory (checked at `action_repeat`, default g's) or an opened index."""
    repeat = int(dyn.action_repeat if action_repeat is None else action_repeat)
    index = data if isinstance(data, DatasetIndex) else open_dataset(data, frame_size, repeat)
    shards = index.select(seeds)
    if not shards:
        raise ArtifactError(f"{index.root / MANIFEST}: none of the seeds {seeds} to evaluate g on")
    dyn = dyn.eval()
    errors: dict[int, tuple[list, list]] = {h: ([], []) for h in horizons}
    for s in shards:
        arr = load_shard(s.path, ("actions", "states"))
        states, actions = torch.from_numpy(arr["states"]).double(), torch.from_numpy(arr["actions"])
        for h in horizons:
            e = _g_errors(dyn, states, actions, h)
            if e is not None:
                errors[h][0].append(e[0])
                errors[h][1].append(e[1])
    out = {"rollouts": len(shards), "seeds": [s.seed for s in shards], "action_repeat": repeat}
    for h in horizons:
        if errors[h][0]:
            pos, head = torch.cat(errors[h][0]).double(), torch.cat(errors[h][1]).double()
            out[f"k{h}"] = {**_g_summary(h, pos, head), "seconds": h * repeat / 50.0}
    return out


def train_dynamics(cfg: WorldModelConfig, data_dir: str | os.PathLike, out_dir: str | os.PathLike,
                   vae_from: str | os.PathLike, horizons: list[int] | None = None, command: str | None = None,
                   resume: bool = False, trainer_kwargs: dict | None = None, **trainer_kw) -> dict:
    """g alone (`fit_dynamics`) on `data_dir`'s rollouts, evaluated on the held-out seeds
    (`evaluate_dynamics` at `horizons` decisions, default ``cfg.eval.dynamics_horizon``), written
    as a checkpoint ``out_dir/world_model`` of g and the VAE of the checkpoint `vae_from` (a frame
    autoencoder, the same at every action repeat), without an MD-RNN: a world model for the
    closed-loop state objective (`attack.objective=state`) at an action repeat no MD-RNN was
    trained at. Returns {"checkpoint", "stages", "metrics", "seconds"}."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    index = open_dataset(data_dir, cfg.frame_size, cfg.action_repeat)
    source, source_manifest = load_world_model(vae_from, cfg.frame_size, cfg.latent, resolution=cfg.resolution)
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    dyn = CarDynamics(cfg.dynamics.hidden, cfg.dynamics.layers, cfg.action_repeat)
    t_all = time.perf_counter()
    stages = {"dynamics": _reuse_or_fit(out, "dynamics", dyn, resume, lambda: fit_dynamics(
        cfg, index, out, dyn, resume=resume, trainer_kwargs=trainer_kwargs, **trainer_kw), keep_rng=False)}
    _, val = index.split(cfg.data.val_fraction, cfg.data.val_seeds)
    seeds = [s.seed for s in val]
    horizons = sorted(set(horizons or [cfg.eval.dynamics_horizon]))
    t0 = time.perf_counter()
    g = evaluate_dynamics(dyn, index, seeds, horizons) if seeds else {}
    stages["evaluate"] = {"seconds": round(time.perf_counter() - t0, 1)}
    seconds = round(time.perf_counter() - t_all, 1)
    validation = {"rollouts": len(seeds), "seeds": seeds, "dynamics_horizons": g}
    if f"k{cfg.eval.dynamics_horizon}" in g:
        validation["dynamics"] = {k: v for k, v in g[f"k{cfg.eval.dynamics_horizon}"].items() if k != "seconds"}
    vae_entry = source_manifest["files"]["vae"]
    mpath = save_world_model(
        out / "world_model", source.vae.cpu(), None, dyn, cfg.frame_size, cfg.action_repeat,
        renderer=index.manifest.get("renderer"), config=cfg.to_dict(), validation=validation,
        command=command or " ".join(sys.argv),
        extra={"data": {"dir": str(index.root), "manifest_sha256": sha256_file(index.root / MANIFEST),
                        "frames": index.manifest.get("frames"), "rollouts": len(index.shards),
                        "policy": index.manifest.get("policy"), "collect": index.manifest.get("config"),
                        "held_out_seeds": seeds},
               "vae_from": {"dir": str(vae_from), "sha256": vae_entry["sha256"],
                            "action_repeat": int(source_manifest["action_repeat"])},
               "training": {"stages": stages, "seconds": seconds}})
    result = {"checkpoint": str(mpath.parent), "stages": stages, "metrics": validation, "seconds": seconds}
    atomic_write_json(out / "train_dynamics.json", result)
    return result


def _targets(out: dict) -> dict:
    t = {}

    def add(name, value, target, higher_is_better=True):
        ok = None if value is None or (isinstance(value, float) and math.isnan(value)) else (
            value >= target if higher_is_better else value <= target)
        t[name] = {"value": value, "target": (">=" if higher_is_better else "<=") + f" {target}", "pass": ok}

    add("one_step_improvement", out["one_step"]["improvement"], TARGETS["one_step_improvement"])
    for k in (10, 25):
        if f"k{k}" in out["open_loop"]:
            add(f"open_loop_improvement_k{k}", out["open_loop"][f"k{k}"]["improvement"],
                TARGETS[f"open_loop_improvement_k{k}"])
    add("action_sensitivity", out["action_sensitivity"]["fraction_true_closer"], TARGETS["action_sensitivity"])
    if "dynamics" in out and out["dynamics"]["horizon"] == 25:
        add("dynamics_median_position_error_25", out["dynamics"]["median_position_error"],
            TARGETS["dynamics_median_position_error_25"], higher_is_better=False)
    return t
