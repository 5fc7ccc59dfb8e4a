"""World-model data: noisy-policy rollouts in compact shards, and a DataModule that streams them.

Collection (`collect`)
    One shard per rollout (one seed = one track), ``shard_<seed>.npz`` (numpy, zip-deflated),
    written atomically. A rollout drives `burn_in` unrecorded decisions (gymnasium's camera
    zooms in during the first simulated second; the attack starts later than that), then
    records up to `decisions` decisions. Step i of a shard holds:

    ==============  ==================  =====================================================
    frames          uint8 (N, S, S)     the newest agent frame before action i
                                        (`gray_to_uint8` of the normalised gray)
    states          float32 (N, 8)      `CarState.as_array()` before action i
    actions         float32 (N, 3)      the env action taken at i (policy + noise, clipped)
    policy_actions  float32 (N, 3)      the policy's own action at i (before the noise)
    rewards         float32 (N,)        the env reward of decision i
    dones           bool (N,)           the episode ended with decision i (only ever the last)
    seed, tau       0-d                 the track seed and the noise strength
    ==============  ==================  =====================================================

    So frame i+1 is what action i led to; the last action's outcome is not stored.
    The noise: tau ~ U[tau_min, tau_max] per rollout; the env action is
    ``clip(policy + tau * [1, 0.5, 0.5] * e_t)`` with e_t an AR(1) standard normal of
    correlation `noise_rho` (a drift that the policy must correct, which takes the car onto the
    grass and back at large tau). Rollouts run in `workers` processes, each with its own env.

    ``manifest.json`` (written last, atomically) lists every shard with its seed, tau, length
    and sha256, and the frame size, action repeat, renderer and collection config.

    The shards are compressed (`np.savez_compressed`); `manifest["bytes_per_1000_frames"]`
    records each data set's disk size.

Reading (`open_dataset`, `WorldModelDataModule`)
    `open_dataset` checks, before any training, that the directory, manifest and every shard
    exist, that each shard is a readable zip whose frames are the expected size, and that its
    sha256 matches the manifest: any failure is one `ArtifactError` line naming the file.
    The held-out split is by seed (whole tracks). `ShardStream` (an IterableDataset) decodes
    `shard_cache` shards at a time and shuffles their samples together: single frames for the
    VAE, or fixed-length windows (frames and/or VAE latents, actions, car states) for the MD-RNN.
"""

from __future__ import annotations

import io
import logging
import math
import multiprocessing as mp
import os
import sys
import time
import zipfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from advrl.io import ArtifactError, atomic_write_bytes, atomic_write_json, read_json, sha256_file
from advrl.policy.checkpoint import CHECKPOINT_POLICIES
from advrl.world_model.config import WorldModelConfig

log = logging.getLogger(__name__)

FORMAT = "advrl.world_model.data/1"
LATENT_FORMAT = "advrl.world_model.latents/1"
MANIFEST = "manifest.json"
SHARD_KEYS = ("frames", "states", "actions", "policy_actions", "rewards", "dones", "seed", "tau")
NOISE_SCALE = np.array([1.0, 0.5, 0.5], dtype=np.float32)  # steer, gas, brake
ACTION_LO = np.array([-1.0, 0.0, 0.0], dtype=np.float32)
ACTION_HI = np.array([1.0, 1.0, 1.0], dtype=np.float32)
STATE_DIM = 8


def shard_name(seed: int) -> str:
    return f"shard_{int(seed):07d}.npz"


# --- actors ------------------------------------------------------------------------------------
def default_policy_path() -> Path:
    """The paper's PPO file when world_model.collect.policy_path is not set (`advrl.utils.install.paper_ppo_file`)."""
    from advrl.utils.install import paper_ppo_file

    return paper_ppo_file("world_model.collect.policy_path")


class CheckpointActor:
    """A policy from a checkpoint file (`advrl.policy.checkpoint.load_policy`: weights only, the
    architecture and its manifest checked), acting with its deterministic Beta mean; picklable
    (each worker loads its own). `name`: "paper_ppo" (path None: `default_policy_path`) or "a2c",
    our agent (path None: the shipped advrl/assets/policy_a2c.pt). `action_repeat`: the env it acts
    in; an a2c checkpoint trained at another is refused."""

    def __init__(self, name: str = "paper_ppo", path: str | os.PathLike | None = None,
                 action_repeat: int | None = None):
        from advrl.policy.config import ASSET_CHECKPOINT

        self.name, self.action_repeat = name, action_repeat
        self.path = Path(path) if path else (default_policy_path() if name == "paper_ppo" else ASSET_CHECKPOINT)
        self._net = None

    def load(self):
        from advrl.policy.checkpoint import load_policy

        self._net = load_policy(self.name, self.path, "cpu", action_repeat=self.action_repeat,
                                config_keys={"action_repeat": "world_model.action_repeat"})
        return self._net

    def __getstate__(self):
        return {**self.__dict__, "_net": None}

    def __call__(self, obs: np.ndarray, info: dict) -> np.ndarray:
        if self._net is None:
            self.load()
        return np.asarray(self._net.act_np(obs), dtype=np.float32)


class ScriptedActor:
    """Policy-free actors for tests and smoke runs: 'straight', 'random', 'weave' (sinusoidal steer)."""

    def __init__(self, kind: str = "weave", seed: int = 0, period: int = 24, gas: float = 0.3):
        if kind not in ("straight", "random", "weave"):
            raise ValueError(f"ScriptedActor kind={kind!r}: allowed straight, random, weave")
        self.kind, self.period, self.gas = kind, int(period), float(gas)
        self.rng = np.random.default_rng(seed)
        self.t = 0

    def __call__(self, obs: np.ndarray, info: dict) -> np.ndarray:
        self.t += 1
        if self.kind == "straight":
            return np.array([0.0, self.gas, 0.0], dtype=np.float32)
        if self.kind == "random":
            return self.rng.uniform(ACTION_LO, ACTION_HI).astype(np.float32)
        steer = 0.6 * math.sin(2 * math.pi * self.t / self.period)
        return np.array([steer, self.gas, 0.0], dtype=np.float32)


def make_actor(policy: str, policy_path: str | None = None, seed: int = 0,
               action_repeat: int | None = None) -> Callable:
    if policy in CHECKPOINT_POLICIES:
        return CheckpointActor(policy, policy_path, action_repeat)
    return ScriptedActor(policy, seed=seed)


def _as_actor(actor):
    """Accept a callable(obs, info) or anything with `act_np(obs)` (e.g. a BetaActorCritic)."""
    if hasattr(actor, "act_np"):
        return lambda obs, info: np.asarray(actor.act_np(obs), dtype=np.float32)
    if not callable(actor):
        raise TypeError(f"actor {actor!r} is neither callable(obs, info) nor has act_np(obs)")
    return actor


def resolve_renderer(name: str) -> str:
    """'auto' -> 'fast' when the fast renderer draws a frame here, else 'gymnasium'."""
    if name != "auto":
        return name
    import advrl  # noqa: F401  (registers the env)
    from advrl.envs.wrappers import make_agent_env

    try:
        env = make_agent_env(2, "fast")
        try:
            obs, _ = env.reset(seed=0)
            env.step(np.array([0.0, 0.0, 0.0], dtype=np.float32))
            ok = obs.shape[-2:] == (96, 96) and np.isfinite(obs).all() and float(obs.std()) > 0.0
        finally:
            env.close()
    except Exception:
        ok = False
    return "fast" if ok else "gymnasium"


# --- collection ------------------------------------------------------------------------------
def rollout(env, actor, seed: int, tau: float, decisions: int, burn_in: int, rho: float,
            rng: np.random.Generator) -> dict:
    """Drive one noisy rollout; returns the shard's arrays (see the module docstring)."""
    act = _as_actor(actor)
    if hasattr(actor, "t"):
        actor.t = 0
    obs, info = env.reset(seed=int(seed))
    done = False
    for _ in range(burn_in):
        obs, _, term, trunc, info = env.step(act(obs, info))
        if term or trunc:
            done = True
            break
    frames, states, actions, clean, rewards, dones = [], [], [], [], [], []
    e = rng.standard_normal(3).astype(np.float32)
    innov = math.sqrt(max(0.0, 1.0 - rho * rho))
    from advrl.geometry.gray import gray_to_uint8

    while not done and len(frames) < decisions:
        frames.append(gray_to_uint8(obs[-1]))
        states.append(info["car_state"].as_array())
        a_clean = np.asarray(act(obs, info), dtype=np.float32).reshape(3)
        a = np.clip(a_clean + tau * NOISE_SCALE * e, ACTION_LO, ACTION_HI).astype(np.float32)
        obs, reward, term, trunc, info = env.step(a)
        done = bool(term or trunc)
        actions.append(a)
        clean.append(a_clean)
        rewards.append(float(reward))
        dones.append(done)
        e = (rho * e + innov * rng.standard_normal(3)).astype(np.float32)
    n = len(frames)
    size = obs.shape[-2:]
    return {
        "frames": np.stack(frames) if n else np.zeros((0, *size), np.uint8),
        "states": np.asarray(states, dtype=np.float32).reshape(n, STATE_DIM),
        "actions": np.asarray(actions, dtype=np.float32).reshape(n, 3),
        "policy_actions": np.asarray(clean, dtype=np.float32).reshape(n, 3),
        "rewards": np.asarray(rewards, dtype=np.float32).reshape(n),
        "dones": np.asarray(dones, dtype=bool).reshape(n),
        "seed": np.asarray(int(seed), dtype=np.int64),
        "tau": np.asarray(float(tau), dtype=np.float32),
    }


def write_shard(path: str | os.PathLike, arrays: dict) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


_WORKER: dict = {}


def _worker_init(action_repeat: int, renderer: str, actor, actor_factory, threads: int) -> None:
    import advrl  # noqa: F401
    from advrl.envs.wrappers import make_agent_env

    torch.set_num_threads(max(1, threads))
    _WORKER["env"] = make_agent_env(action_repeat, renderer)
    _WORKER["actor"] = actor if actor is not None else actor_factory()


def _worker_rollout(task: tuple) -> dict:
    seed, tau, noise_seed, path, decisions, burn_in, rho = task
    t0 = time.perf_counter()
    arrays = rollout(_WORKER["env"], _WORKER["actor"], seed, tau, decisions, burn_in, rho,
                     np.random.default_rng(noise_seed))
    n = int(arrays["frames"].shape[0])
    entry = {"file": Path(path).name, "seed": int(seed), "tau": float(tau), "n": n,
             "terminated": bool(arrays["dones"][-1]) if n else True,
             "seconds": round(time.perf_counter() - t0, 3)}
    if n >= 2:
        write_shard(path, arrays)
        entry["sha256"] = sha256_file(path)
        entry["bytes"] = os.path.getsize(path)
    return entry


def collect(cfg: WorldModelConfig, out_dir: str | os.PathLike, actor=None,
            actor_factory: Callable[[], Callable] | None = None, command: str | None = None,
            progress: bool = True) -> dict:
    """Collect `cfg.collect` rollouts into `out_dir` (shards + manifest.json); returns the manifest.

    `actor`: a callable(obs (4, 96, 96), info) -> env action (3,), or a module with `act_np`
    (pickled to each worker when workers > 1); `actor_factory`: a picklable zero-argument callable
    building one in each worker. Neither: `cfg.collect.policy`.
    """
    c = cfg.collect
    out = Path(out_dir)
    if (out / MANIFEST).exists():
        raise ArtifactError(f"{out / MANIFEST}: a data set is already here; collect into a new directory")
    checked = None  # a checkpoint policy loaded here first: the in-process collection acts with it
    if actor is None and actor_factory is None:
        actor_factory = _PolicyFactory(c.policy, c.policy_path, c.seed, cfg.action_repeat)
        if c.policy in CHECKPOINT_POLICIES:
            checked = actor_factory()
            checked.load()  # a missing, corrupt or mismatched checkpoint: one line, nothing written
    out.mkdir(parents=True, exist_ok=True)
    renderer = resolve_renderer(c.renderer)
    seeds = c.seeds()
    rng = np.random.default_rng(c.seed)
    taus = rng.uniform(c.tau_min, c.tau_max, size=len(seeds))
    noise_seeds = rng.integers(0, 2**31 - 1, size=len(seeds))
    tasks = [(s, float(t), int(ns), str(out / shard_name(s)), c.decisions, c.burn_in, c.noise_rho)
             for s, t, ns in zip(seeds, taus, noise_seeds, strict=True)]
    t0 = time.perf_counter()
    entries = []
    workers = min(c.workers, len(tasks))
    initargs = (cfg.action_repeat, renderer, actor, actor_factory, 1)
    if workers <= 1:
        _worker_init(cfg.action_repeat, renderer, actor if actor is not None else checked, actor_factory, 1)
        try:
            for task in tasks:
                entries.append(_worker_rollout(task))
                _progress(progress, len(entries), len(tasks), t0)
        finally:
            if "env" in _WORKER:
                _WORKER["env"].close()
            _WORKER.clear()
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_worker_init, initargs=initargs) as pool:
            for entry in pool.imap_unordered(_worker_rollout, tasks):
                entries.append(entry)
                _progress(progress, len(entries), len(tasks), t0)
    seconds = time.perf_counter() - t0
    entries.sort(key=lambda e: e["seed"])
    shards = [e for e in entries if "sha256" in e]
    skipped = [e["seed"] for e in entries if "sha256" not in e]
    frames = sum(e["n"] for e in shards)
    nbytes = sum(e["bytes"] for e in shards)
    from advrl.utils.runinfo import git_commit

    manifest = {
        "format": FORMAT,
        "frame_size": cfg.frame_size,
        "frame_dtype": "uint8",
        "frame_encoding": "gray_to_uint8: round((gray + 1) * 128), gray = rgb . [0.299, 0.587, 0.114] / 128 - 1",
        "action_repeat": cfg.action_repeat,
        "renderer": renderer,
        "policy": "custom" if (actor is not None or not isinstance(actor_factory, _PolicyFactory)) else c.policy,
        "config": {"collect": _plain(c), "frame_size": cfg.frame_size, "action_repeat": cfg.action_repeat},
        "seeds": [e["seed"] for e in shards],
        "skipped_seeds": skipped,
        "shards": shards,
        "frames": frames,
        "bytes": nbytes,
        "bytes_per_1000_frames": round(1000 * nbytes / max(frames, 1)),
        "seconds": round(seconds, 1),
        "frames_per_s": round(frames / max(seconds, 1e-9), 1),
        "command": command or " ".join(sys.argv),
        "git": git_commit(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if not shards:
        raise ArtifactError(f"{out}: no rollout lasted 2 decisions; nothing written")
    atomic_write_json(out / MANIFEST, manifest)
    log.info("collected %d rollouts, %d frames, %.1f MB (%.0f B per 1,000 frames) in %.0f s -> %s",
             len(shards), frames, nbytes / 1e6, manifest["bytes_per_1000_frames"], seconds, out)
    return manifest


class _PolicyFactory:
    def __init__(self, policy: str, path: str | None, seed: int, action_repeat: int | None = None):
        self.policy, self.path, self.seed, self.action_repeat = policy, path, seed, action_repeat

    def __call__(self):
        return make_actor(self.policy, self.path, self.seed, self.action_repeat)


def _progress(on: bool, done: int, total: int, t0: float) -> None:
    if on and (done == total or done % max(1, total // 20) == 0):
        dt = time.perf_counter() - t0
        print(f"collect: {done}/{total} rollouts, {dt:.0f} s", flush=True)


def _plain(dc) -> dict:
    from dataclasses import asdict

    return asdict(dc)


# --- verified reading ---------------------------------------------------------------------
@dataclass(frozen=True)
class ShardInfo:
    path: Path
    seed: int
    tau: float
    n: int


@dataclass
class DatasetIndex:
    root: Path
    manifest: dict
    shards: list[ShardInfo]

    @property
    def frame_size(self) -> int:
        return int(self.manifest["frame_size"])

    def split(self, val_fraction: float = 0.1, val_seeds: Sequence[int] = ()) -> tuple[list, list]:
        """(train, held-out) shards by seed: `val_seeds` if given, else the highest seeds."""
        seeds = sorted(s.seed for s in self.shards)
        if val_seeds:
            held = set(int(s) for s in val_seeds)
            missing = held - set(seeds)
            if missing:
                raise ArtifactError(f"{self.root / MANIFEST}: held-out seeds {sorted(missing)} are not in the data")
        else:
            k = 0 if val_fraction <= 0 or len(seeds) < 2 else max(1, round(val_fraction * len(seeds)))
            held = set(seeds[len(seeds) - k:])
        train = [s for s in self.shards if s.seed not in held]
        val = [s for s in self.shards if s.seed in held]
        return train, val

    def select(self, seeds: Sequence[int]) -> list[ShardInfo]:
        want = set(int(s) for s in seeds)
        return [s for s in self.shards if s.seed in want]


def _npy_header(zf: zipfile.ZipFile, key: str) -> tuple[tuple, np.dtype]:
    with zf.open(f"{key}.npy") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    return shape, dtype


def check_shard_file(path: Path, frame_size: int | None, n: int | None = None) -> None:
    """The shard is a readable zip with all keys, frames (n, S, S) uint8; else `ArtifactError`."""
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            missing = [k for k in SHARD_KEYS if f"{k}.npy" not in names]
            if missing:
                raise ArtifactError(f"{path}: shard lacks arrays {missing}")
            shape, dtype = _npy_header(zf, "frames")
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        if isinstance(e, ArtifactError):
            raise
        raise ArtifactError(f"{path}: not a readable .npz shard (truncated or corrupt: {e})") from None
    if len(shape) != 3 or dtype != np.uint8:
        raise ArtifactError(f"{path}: frames are {dtype} {shape}, expected uint8 (N, S, S)")
    if frame_size is not None and tuple(shape[1:]) != (frame_size, frame_size):
        raise ArtifactError(f"{path}: frames are {shape[1]}x{shape[2]} but the model config has "
                            f"world_model.frame_size={frame_size}")
    if n is not None and shape[0] != n:
        raise ArtifactError(f"{path}: {shape[0]} frames but the manifest says {n}")


def open_dataset(data_dir: str | os.PathLike, frame_size: int | None = None,
                 action_repeat: int | None = None, verify: bool = True) -> DatasetIndex:
    """Read and verify a data set (see the module docstring); raises one-line `ArtifactError`s."""
    root = Path(data_dir)
    if not root.is_dir():
        raise ArtifactError(f"{root}: data directory not found (run the collect task first)")
    mpath = root / MANIFEST
    if not mpath.is_file():
        what = "is empty" if not any(root.iterdir()) else "has no manifest.json"
        raise ArtifactError(f"{mpath}: not found: {root} {what} (run the collect task first)")
    m = read_json(mpath)
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise ArtifactError(f"{mpath}: not a world-model data manifest (format {m.get('format') if isinstance(m, dict) else None!r}, expected {FORMAT!r})")
    if frame_size is not None and int(m["frame_size"]) != int(frame_size):
        raise ArtifactError(f"{mpath}: frames are {m['frame_size']}x{m['frame_size']} but the model config "
                            f"has world_model.frame_size={frame_size}")
    if action_repeat is not None and int(m["action_repeat"]) != int(action_repeat):
        raise ArtifactError(f"{mpath}: collected with action_repeat={m['action_repeat']} but the config has "
                            f"world_model.action_repeat={action_repeat}")
    if not m.get("shards"):
        raise ArtifactError(f"{mpath}: lists no shards")
    shards = []
    for e in m["shards"]:
        p = root / e["file"]
        if not p.is_file():
            raise ArtifactError(f"{p}: shard listed in {mpath} not found")
        if verify:
            check_shard_file(p, int(m["frame_size"]), int(e["n"]))
            digest = sha256_file(p)
            if digest != e["sha256"]:
                raise ArtifactError(f"{p}: sha256 {digest[:16]}... does not match the manifest's "
                                    f"{e['sha256'][:16]}... (truncated or modified)")
        shards.append(ShardInfo(p, int(e["seed"]), float(e["tau"]), int(e["n"])))
    return DatasetIndex(root, m, shards)


def load_shard(path: str | os.PathLike, keys: Sequence[str] = SHARD_KEYS) -> dict:
    try:
        with np.load(path) as z:
            return {k: z[k] for k in keys}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as e:
        raise ArtifactError(f"{path}: cannot read shard ({e})") from None


# --- latents (written by train.encode_latents, read here) ------------------------------------
def latent_path(latent_dir: Path, shard: ShardInfo) -> Path:
    return Path(latent_dir) / shard.path.name


def open_latents(latent_dir: str | os.PathLike, shards: Sequence[ShardInfo], latent: int | None = None) -> dict:
    root = Path(latent_dir)
    m = read_json(root / MANIFEST)
    if m.get("format") != LATENT_FORMAT:
        raise ArtifactError(f"{root / MANIFEST}: not a latent manifest")
    if latent is not None and int(m["latent"]) != int(latent):
        raise ArtifactError(f"{root / MANIFEST}: latents have {m['latent']} dims, the model {latent}")
    files = {e["file"]: e for e in m["shards"]}
    for s in shards:
        p = latent_path(root, s)
        if s.path.name not in files or not p.is_file():
            raise ArtifactError(f"{p}: latent shard for {s.path.name} not found")
    return m


# --- streaming -----------------------------------------------------------------------------
class ShardStream(IterableDataset):
    """Samples from shards, `cache` shards decoded at a time (their samples shuffled together).

    mode 'frames': {"frame": uint8 (S, S)}.
    mode 'sequences': windows of L = seq_len actions: {"actions" (L, 3), "states" (L+1, 8)} plus
    "frames" uint8 (L+1, S, S) when `with_frames`, and "mu", "logvar" (L+1, D) when `latent_dir`.
    Windows start at a random offset then every `stride` steps (evenly from 0 when not shuffled).
    """

    def __init__(self, shards: Sequence[ShardInfo], mode: str = "frames", seq_len: int = 32,
                 stride: int = 8, shuffle: bool = True, cache: int = 8, seed: int = 0,
                 latent_dir: str | os.PathLike | None = None, with_frames: bool = True):
        if mode not in ("frames", "sequences"):
            raise ValueError(f"mode={mode!r}: allowed frames, sequences")
        if mode == "frames" and not with_frames:
            raise ValueError("mode='frames' needs with_frames=True")
        self.shards = list(shards)
        self.mode, self.seq_len, self.stride = mode, int(seq_len), int(stride)
        self.shuffle, self.cache, self.seed = shuffle, int(cache), int(seed)
        self.latent_dir = Path(latent_dir) if latent_dir else None
        self.with_frames = with_frames
        self._epoch = 0

    def __len__(self) -> int:  # an estimate for progress bars (exact when not shuffled)
        if self.mode == "frames":
            return sum(s.n for s in self.shards)
        return sum(len(range(0, max(0, s.n - self.seq_len), self.stride)) for s in self.shards)

    def _keys(self) -> list[str]:
        if self.mode == "frames":
            return ["frames"]
        return (["frames"] if self.with_frames else []) + ["actions", "states"]

    def _load(self, shard: ShardInfo) -> dict:
        arr = load_shard(shard.path, self._keys())
        if self.mode == "sequences" and self.latent_dir is not None:
            z = load_shard(latent_path(self.latent_dir, shard), ("mu", "logvar"))
            if z["mu"].shape[0] != shard.n:
                raise ArtifactError(f"{latent_path(self.latent_dir, shard)}: {z['mu'].shape[0]} latents, shard has {shard.n}")
            arr.update(z)
        return arr

    def _starts(self, n: int, rng: np.random.Generator) -> list[int]:
        last = n - 1 - self.seq_len  # window [s, s + L] inclusive must fit
        if last < 0:
            return []
        off = int(rng.integers(0, min(self.stride, last + 1))) if self.shuffle else 0
        return list(range(off, last + 1, self.stride))

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        rng = np.random.default_rng([self.seed, self._epoch, wid])
        self._epoch += 1
        order = list(self.shards)
        if self.shuffle:
            rng.shuffle(order)
        order = order[wid::nw]
        for i in range(0, len(order), self.cache):
            group = [(s, self._load(s)) for s in order[i:i + self.cache]]
            if self.mode == "frames":
                idx = [(k, j) for k, (s, _) in enumerate(group) for j in range(s.n)]
            else:
                idx = [(k, j) for k, (s, _) in enumerate(group) for j in self._starts(s.n, rng)]
            if self.shuffle:
                rng.shuffle(idx)
            for k, j in idx:
                arr = group[k][1]
                if self.mode == "frames":
                    yield {"frame": arr["frames"][j]}
                else:
                    L = self.seq_len
                    out = {"actions": arr["actions"][j:j + L], "states": arr["states"][j:j + L + 1]}
                    if self.with_frames:
                        out["frames"] = arr["frames"][j:j + L + 1]
                    if "mu" in arr:
                        out["mu"] = arr["mu"][j:j + L + 1]
                        out["logvar"] = arr["logvar"][j:j + L + 1]
                    yield out


class WorldModelDataModule(L.LightningDataModule):
    """Train / held-out streams of frames (VAE) or windows (MD-RNN), split by seed.

    The data set is opened and verified in the constructor (sha256, frame size, action repeat),
    so a bad directory fails before any model is built.
    """

    def __init__(self, data_dir: str | os.PathLike, frame_size: int | None = 96, action_repeat: int | None = None,
                 mode: str = "frames", batch_size: int = 64, seq_len: int = 32, seq_stride: int = 8,
                 val_fraction: float = 0.1, val_seeds: Sequence[int] = (), shard_cache: int = 8,
                 num_workers: int = 0, latent_dir: str | os.PathLike | None = None,
                 train_frames: bool | None = None, seed: int = 0, verify: bool = True,
                 index: DatasetIndex | None = None):
        super().__init__()
        self.index = index if index is not None else open_dataset(data_dir, frame_size, action_repeat, verify)
        self.train_shards, self.val_shards = self.index.split(val_fraction, val_seeds)
        if not self.train_shards:
            raise ArtifactError(f"{self.index.root / MANIFEST}: no training shards left after the held-out split")
        if latent_dir is not None:
            open_latents(latent_dir, self.train_shards + self.val_shards)
        self.mode, self.batch_size, self.num_workers = mode, int(batch_size), int(num_workers)
        self.seq_len, self.seq_stride, self.shard_cache, self.seed = seq_len, seq_stride, shard_cache, seed
        self.latent_dir = latent_dir
        # Training windows carry frames only when there are no latents to train on.
        self.train_frames = (latent_dir is None) if train_frames is None else train_frames

    def _stream(self, shards, shuffle: bool, with_frames: bool) -> ShardStream:
        return ShardStream(shards, self.mode, self.seq_len, self.seq_stride if shuffle else self.seq_len,
                           shuffle, self.shard_cache, self.seed, self.latent_dir, with_frames)

    def train_dataloader(self) -> DataLoader:
        ds = self._stream(self.train_shards, True, self.mode == "frames" or self.train_frames)
        return DataLoader(ds, batch_size=self.batch_size, num_workers=self.num_workers,
                          persistent_workers=self.num_workers > 0)

    def val_dataloader(self) -> DataLoader | list:
        if not self.val_shards:
            return []
        ds = self._stream(self.val_shards, False, True)
        return DataLoader(ds, batch_size=self.batch_size, num_workers=0)
