"""Save / load the world model (VAE, MD-RNN, g) as weights-only files plus a JSON manifest.

A checkpoint is a directory:

    vae.pt, mdrnn.pt, dynamics.pt   state dicts (tensors only), each written atomically; the
                                    MD-RNN may be left out (g and the VAE only: a world model
                                    that predicts car states, not frames)
    manifest.json                   written last: format, frame_size, resolution, latent,
                                    action_repeat, renderer, each part's constructor config,
                                    file sha256s, training config, command, git commit,
                                    validation figures

Loading verifies each file's sha256, reads it with ``torch.load(weights_only=True)`` (a pickled
object is refused), refuses weights that hold NaN or inf (naming the file and the tensor), a
manifest part without its file, sha256 or config, and a checkpoint made for another frame size,
latent size, resolution or action repeat than the caller's, with a one-line `ArtifactError`
naming the file and both values.
"""

from __future__ import annotations

import io
import os
import sys
import time
from pathlib import Path

import torch

from advrl.io import (
    ArtifactError,
    atomic_write_bytes,
    atomic_write_json,
    read_json,
    refuse_non_finite,
    sha256_file,
)
from advrl.world_model.dynamics import CarDynamics
from advrl.world_model.mdrnn import MDRNN
from advrl.world_model.predictor import WorldModel
from advrl.world_model.vae import VAE

FORMAT = "advrl.world_model.checkpoint/1"
MANIFEST = "manifest.json"


def _save_state(path: Path, module: torch.nn.Module) -> str:
    buf = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in module.state_dict().items()}, buf)
    atomic_write_bytes(path, buf.getvalue())
    return sha256_file(path)


def save_world_model(out_dir: str | os.PathLike, vae: VAE, mdrnn: MDRNN | None, dynamics: CarDynamics | None,
                     frame_size: int, action_repeat: int, renderer: str | None = None,
                     config: dict | None = None, validation: dict | None = None,
                     command: str | None = None, extra: dict | None = None) -> Path:
    """Write the checkpoint directory; returns the manifest's path."""
    from advrl.utils.runinfo import git_commit

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    modules = {"vae": vae, "mdrnn": mdrnn, "dynamics": dynamics}
    files = {}
    for name, mod in modules.items():
        if mod is None:
            continue
        path = out / f"{name}.pt"
        files[name] = {"file": path.name, "sha256": _save_state(path, mod), "bytes": path.stat().st_size,
                       "config": mod.config()}
    manifest = {
        "format": FORMAT,
        "frame_size": int(frame_size),
        "resolution": vae.resolution,
        "latent": vae.latent,
        "action_repeat": int(action_repeat),
        "renderer": renderer,
        "files": files,
        "config": config or {},
        "validation": validation or {},
        "command": command or " ".join(sys.argv),
        "git": git_commit(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **(extra or {}),
    }
    mpath = out / MANIFEST
    atomic_write_json(mpath, manifest)
    return mpath


def _load_state(path: Path, sha: str) -> dict:
    if not path.is_file():
        raise ArtifactError(f"{path}: checkpoint file not found")
    digest = sha256_file(path)
    if digest != sha:
        raise ArtifactError(f"{path}: sha256 {digest[:16]}... does not match the manifest's {sha[:16]}...")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # UnpicklingError for pickled objects, RuntimeError for junk
        raise ArtifactError(f"{path}: refused: not a weights-only state dict ({str(e).splitlines()[0][:200]})") from None
    if not isinstance(sd, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in sd.items()):
        raise ArtifactError(f"{path}: refused: not a state dict of tensors")
    refuse_non_finite(sd, path)
    return sd


def _check_entry(mpath: Path, name: str, entry) -> None:
    """A manifest's part entry must give its file, sha256 and constructor config."""
    kinds = {"file": str, "sha256": str, "config": dict}
    if not isinstance(entry, dict):
        raise ArtifactError(f"{mpath}: part {name!r} is a {type(entry).__name__}, expected an object with "
                            f"{', '.join(kinds)}")
    bad = [k for k, kind in kinds.items() if not isinstance(entry.get(k), kind)]
    if bad:
        raise ArtifactError(f"{mpath}: part {name!r} lacks {' and '.join(repr(k) for k in bad)} (each part needs "
                            f"{', '.join(kinds)}); re-save the world model")


# What a load takes from the manifest (its timestamps, command and validation figures aside).
LOADED_FIELDS = ("format", "frame_size", "resolution", "latent", "action_repeat", "files")


def checkpoint_digests(ckpt_dir: str | os.PathLike) -> dict[str, str | None]:
    """{file name: digest} of what a load of this checkpoint depends on: each part's sha256, and the
    manifest's `LOADED_FIELDS` (re-saving the same weights gives the same digests). As far as the
    manifest can be read (`load_world_model` names what is wrong with it): None for a missing file."""
    from advrl.io.digest import file_digests, sha256_json

    root = Path(ckpt_dir)
    root = root if root.is_dir() or not root.suffix else root.parent
    mpath = root / MANIFEST
    try:
        manifest = read_json(mpath)
        parts = manifest.get("files", {})
        files = [root / e["file"] for e in parts.values() if isinstance(e, dict) and isinstance(e.get("file"), str)]
        loaded = sha256_json({k: manifest.get(k) for k in LOADED_FIELDS})
    except (ArtifactError, AttributeError):
        files, loaded = [], (sha256_file(mpath) if mpath.is_file() else None)
    return {MANIFEST: loaded, **file_digests(files)}


def read_manifest(ckpt_dir: str | os.PathLike, frame_size: int | None = None, latent: int | None = None,
                  action_repeat: int | None = None, resolution: int | None = None) -> dict:
    root = Path(ckpt_dir)
    mpath = root / MANIFEST if root.is_dir() or not root.suffix else root
    m = read_json(mpath)
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise ArtifactError(f"{mpath}: not a world-model checkpoint manifest (expected format {FORMAT!r})")
    for key, want in (("frame_size", frame_size), ("latent", latent), ("action_repeat", action_repeat),
                      ("resolution", resolution)):
        if want is not None and int(m.get(key, -1)) != int(want):
            raise ArtifactError(f"{mpath}: made for {key}={m.get(key)} but this run has world_model.{key}={want}; "
                                f"retrain the world model or change the config")
    return m


def load_world_model(ckpt_dir: str | os.PathLike, frame_size: int | None = None, latent: int | None = None,
                     action_repeat: int | None = None, resolution: int | None = None,
                     map_location: str | torch.device = "cpu", mode: str = "mean") -> tuple[WorldModel, dict]:
    """Verified load -> (WorldModel in eval mode, manifest). Expected sizes: None = accept any."""
    m = read_manifest(ckpt_dir, frame_size, latent, action_repeat, resolution)
    root = Path(ckpt_dir)
    root = root if root.is_dir() else root.parent
    files = m.get("files", {})
    if not isinstance(files, dict):
        raise ArtifactError(f"{root / MANIFEST}: 'files' is a {type(files).__name__}, expected an object of parts")
    if "vae" not in files:
        raise ArtifactError(f"{root / MANIFEST}: lists no vae file")
    if "mdrnn" not in files and "dynamics" not in files:
        raise ArtifactError(f"{root / MANIFEST}: lists neither an mdrnn nor a dynamics file (a world model needs "
                            f"one of them)")
    builders = {"vae": VAE, "mdrnn": MDRNN, "dynamics": CarDynamics}
    mods = {}
    for name, entry in files.items():
        if name not in builders:
            raise ArtifactError(f"{root / MANIFEST}: unknown part {name!r}")
        _check_entry(root / MANIFEST, name, entry)
        path = root / entry["file"]
        sd = _load_state(path, entry["sha256"])
        try:
            mod = builders[name](**entry["config"])
            mod.load_state_dict(sd)
        except (TypeError, RuntimeError, ValueError) as e:
            raise ArtifactError(f"{path}: does not fit its manifest config ({str(e).splitlines()[0][:200]})") from None
        mods[name] = mod
    if mods["vae"].latent != int(m["latent"]) or mods["vae"].resolution != int(m["resolution"]):
        raise ArtifactError(f"{root / 'vae.pt'}: latent/resolution differ from the manifest's")
    dyn = mods.get("dynamics")
    if dyn is not None and dyn.action_repeat != int(m["action_repeat"]):
        raise ArtifactError(f"{root / 'dynamics.pt'}: action_repeat={dyn.action_repeat} but the manifest says "
                            f"{m['action_repeat']}")
    wm = WorldModel(mods["vae"], mods.get("mdrnn"), dyn, mode=mode).to(map_location)
    wm.eval()
    return wm, m


def load_configured_world_model(wm_cfg, action_repeat: int, map_location=None,
                                keys: tuple[str, str] = ("world_model.action_repeat", "env.action_repeat")
                                ) -> tuple[WorldModel, dict]:
    """(the world model of `wm_cfg` (the config's `world_model` group: its checkpoint directory,
    sizes and action repeat) frozen, its manifest) serving decisions of `action_repeat` frames:
    a model trained at action repeat r serves multiples of r, its g composed. `keys`: the config
    keys of the two repeats, for the refusal to name what to change."""
    from advrl.config.checks import ConfigError

    where = wm_cfg.checkpoint_dir()
    world, manifest = load_world_model(where, frame_size=96, latent=wm_cfg.latent, resolution=wm_cfg.resolution,
                                       map_location=map_location)
    trained = int(manifest["action_repeat"])
    if int(wm_cfg.action_repeat) != trained:
        raise ConfigError(f"{keys[0]}={int(wm_cfg.action_repeat)}: the world model in {where} was trained at "
                          f"action repeat {trained}: set it to {trained}, or use a world model trained at the other")
    if action_repeat % trained:
        raise ConfigError(f"{keys[1]}={action_repeat}: the world model in {where} was trained at action repeat "
                          f"{trained} and serves multiples of it only (composed)")
    if action_repeat != trained:  # one decision = action_repeat / trained of the model's, g composed
        world = world.with_repeat(action_repeat // trained)
    for prm in world.parameters():
        prm.requires_grad_(False)
    return world, manifest
