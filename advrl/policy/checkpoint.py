"""Saving and loading driving-policy checkpoints, verified, with one-line errors.

Two kinds of file load into a `BetaActorCritic`:

- ``paper_ppo``: the paper's released PPO weights, a legacy ``torch.save`` of a bare state dict
  (``cnn_base.*``, ``v.*``, ``fc.*``, ``alpha_head.*``, ``beta_head.*``). Trained at action repeat 8.
- ``a2c``: our own policy, ``{"state_dict": ..., "meta": {"arch": "paper_beta_cnn",
  "action_repeat": 2, "frame_stack": 4, ...}}`` written by `save_policy_checkpoint` atomically
  (temporary file + ``os.replace``) with a JSON manifest beside it (``<name>.json``: sha256, meta,
  config, command, git commit, evaluation). A Lightning ``.ckpt`` of `advrl.policy.a2c` or
  `advrl.policy.bc` (parameters under ``net.``) is accepted too.

Every file is read with ``torch.load(..., weights_only=True)``: a file that holds pickled objects
other than tensors and plain containers is refused, never executed. Problems raise
`CheckpointError` (a ValueError) naming the file and what was expected.
"""

from __future__ import annotations

import json
import os
import pickle
import time
from pathlib import Path
from typing import Any

import torch

from advrl.io import ArtifactError, atomic_write_json, atomic_write_with, refuse_non_finite, sha256_file
from advrl.policy.networks import BetaActorCritic
from advrl.utils.runinfo import git_commit as runinfo_git_commit

CHECKPOINT_POLICIES = ("a2c", "paper_ppo")  # the policies loaded from checkpoint files here
ARCH = BetaActorCritic.arch
PAPER_PPO_META = {"arch": ARCH, "action_repeat": 8, "frame_stack": 4, "source": "paper (xtma PPO)"}


class CheckpointError(ArtifactError):
    """A policy checkpoint is missing, unreadable, unsafe, or does not fit the expected policy."""


# --- files -----------------------------------------------------------------------------------------
def manifest_path(path: str | os.PathLike) -> Path:
    """The manifest beside a checkpoint: ``policy_a2c.pt`` -> ``policy_a2c.json``."""
    return Path(path).with_suffix(".json")


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_json(path, obj)


def git_commit() -> str | None:
    """The commit of the checkout advrl runs from (None outside a checkout)."""
    sha = runinfo_git_commit()["commit"]
    return None if sha == "unknown" else sha


def save_policy_checkpoint(
    path: str | os.PathLike,
    net: BetaActorCritic,
    meta: dict,
    config: dict | None = None,
    command: str | None = None,
    evaluation: dict | None = None,
) -> dict:
    """Write ``{"state_dict", "meta"}`` atomically and its manifest beside it; returns the manifest."""
    path = Path(path)
    meta = {"arch": ARCH, "frame_stack": net.cnn_base[0].in_channels, **meta}
    for key in ("action_repeat", "frame_stack"):
        if key not in meta:
            raise ValueError(f"meta must give {key!r} (the env the policy was trained in)")
    payload = {"state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}, "meta": meta}
    atomic_write_with(path, lambda f: torch.save(payload, f))
    manifest = {
        "file": path.name,
        "sha256": sha256_file(path),
        "bytes": path.stat().st_size,
        "meta": meta,
        "config": config or {},
        "command": command,
        "git_commit": git_commit(),
        "evaluation": evaluation or {},
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "torch": torch.__version__,
    }
    write_json_atomic(manifest_path(path), manifest)
    return manifest


def update_manifest(path: str | os.PathLike, **fields) -> dict:
    """Add or replace fields of a checkpoint's manifest (e.g. an evaluation made after saving)."""
    mpath = manifest_path(path)
    manifest = json.loads(mpath.read_text())
    manifest.update(fields)
    write_json_atomic(mpath, manifest)
    return manifest


# --- loading ---------------------------------------------------------------------------------------
def _first_sentence(e: BaseException, limit: int = 160) -> str:
    text = " ".join(str(e).split())
    for stop in (". ", " was not an allowed"):
        if stop in text:
            text = text[: text.index(stop)]
    return text[:limit] or type(e).__name__


def _torch_load(path: Path, device) -> Any:
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as e:
        if "weights only" in str(e).lower() or "weights_only" in str(e).lower():
            detail = str(e)
            hint = ""
            if "GLOBAL " in detail:
                hint = "GLOBAL " + detail.split("GLOBAL ", 1)[1].split()[0]
            raise CheckpointError(
                f"policy checkpoint {path} holds pickled objects other than tensors, refused "
                f"(loaded with weights_only=True; expected a state dict of tensors{'; found ' + hint if hint else ''})"
            ) from None
        raise CheckpointError(
            f"policy checkpoint {path} is corrupt or not a torch file ({_first_sentence(e)})"
        ) from None
    except (EOFError, RuntimeError, OSError, ValueError, AttributeError, KeyError, IndexError) as e:
        raise CheckpointError(
            f"policy checkpoint {path} is truncated or not a torch checkpoint ({type(e).__name__}: {_first_sentence(e)})"
        ) from None


def _split_payload(obj: Any, path: Path) -> tuple[dict, dict | None]:
    """(state_dict, meta or None) from a bare state dict, our payload, or a Lightning checkpoint."""
    if not isinstance(obj, dict):
        raise CheckpointError(
            f"policy checkpoint {path} holds a {type(obj).__name__}, expected a dict of tensors"
        )
    if "state_dict" in obj and isinstance(obj["state_dict"], dict):
        sd = obj["state_dict"]
        meta = obj.get("meta")
        if "pytorch-lightning_version" in obj:  # Lightning: parameters of the module's `net`
            sd = {k[len("net.") :]: v for k, v in sd.items() if k.startswith("net.")}
            meta = (obj.get("hyper_parameters") or {}).get("meta") or meta
        return sd, meta
    return obj, None


def _check_architecture(sd: dict, path: Path, frame_stack: int) -> None:
    expected = BetaActorCritic(in_frames=frame_stack).state_dict()
    bad = [k for k, v in sd.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(
            f"policy checkpoint {path}: entries {bad[:3]} are not tensors, expected a state dict"
        )
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected]
    shapes = [
        f"{k} {tuple(sd[k].shape)} != {tuple(v.shape)}"
        for k, v in expected.items()
        if k in sd and tuple(sd[k].shape) != tuple(v.shape)
    ]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} keys (e.g. {', '.join(missing[:3])})")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} keys (e.g. {', '.join(unexpected[:3])})")
        if shapes:
            parts.append(f"shape mismatch ({'; '.join(shapes[:3])})")
        raise CheckpointError(
            f"policy checkpoint {path} does not fit the {ARCH} architecture (BetaActorCritic, "
            f"{frame_stack} frames): {'; '.join(parts)}"
        )


def _verify_manifest(path: Path) -> dict | None:
    mpath = manifest_path(path)
    if not mpath.exists():
        return None
    try:
        manifest = json.loads(mpath.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"manifest {mpath} of policy checkpoint {path} is unreadable ({e})") from None
    want = manifest.get("sha256")
    if want:
        got = sha256_file(path)
        if got != want:
            raise CheckpointError(
                f"policy checkpoint {path} has sha256 {got[:12]}..., its manifest {mpath.name} expects "
                f"{want[:12]}... (file changed or corrupt)"
            )
    return manifest


def load_policy(
    name: str,
    checkpoint: str | os.PathLike,
    device: str | torch.device = "cpu",
    action_repeat: int | None = None,
    frame_stack: int | None = None,
    config_keys: dict[str, str] | None = None,
) -> BetaActorCritic:
    """Load policy `name` ("a2c" or "paper_ppo") from `checkpoint` onto `device`, in eval mode.

    `action_repeat` / `frame_stack`: the env it will be used in; a checkpoint whose meta records
    other values is refused (None: not checked). The paper's PPO file has no meta (it was trained
    at action repeat 8, frame stack 4: `PAPER_PPO_META`); it is only checked for its frame stack,
    so it can be evaluated at other action repeats on purpose.
    `config_keys` ({"action_repeat": key, "frame_stack": key}) names the config keys those values
    came from, for the refusal to name what to change. Weights holding NaN or inf are refused.
    The loaded meta (or `PAPER_PPO_META`) is attached as ``net.meta``.
    """
    keys = {"action_repeat": "the env uses action_repeat", "frame_stack": "the env uses frame_stack"}
    keys.update({k: f"this run has {v}" for k, v in (config_keys or {}).items()})
    if name not in CHECKPOINT_POLICIES:
        raise CheckpointError(f"unknown policy {name!r}; allowed: {', '.join(CHECKPOINT_POLICIES)}")
    if checkpoint is None or str(checkpoint) == "":
        raise CheckpointError(f"policy {name!r} needs a checkpoint path (policy.checkpoint is empty)")
    path = Path(checkpoint).expanduser()
    if not path.is_file():
        what = "a directory" if path.is_dir() else "missing"
        raise CheckpointError(
            f"policy checkpoint {path} is {what}; expected the {name} checkpoint file "
            + ("(the paper PPO state dict, ppo_carracing_xtma.pkl, from the authors' code release: give its path "
               "with policy.checkpoint=<file> or ADVRL_PAPER_PPO=<file>)" if name == "paper_ppo"
               else "(e.g. advrl/assets/policy_a2c.pt)")
        )
    manifest = _verify_manifest(path)
    sd, meta = _split_payload(_torch_load(path, "cpu"), path)
    if meta is None and manifest is not None:
        meta = manifest.get("meta")
    if meta is None and name == "paper_ppo":
        meta = dict(PAPER_PPO_META)
    meta = dict(meta or {})
    if meta.get("arch", ARCH) != ARCH:
        raise CheckpointError(f"policy checkpoint {path} has arch {meta.get('arch')!r}, expected {ARCH!r}")
    stack = int(meta.get("frame_stack", 4))
    if frame_stack is not None and stack != frame_stack:
        raise CheckpointError(
            f"policy checkpoint {path} was trained with frame_stack={stack}, but {keys['frame_stack']}={frame_stack}"
        )
    if action_repeat is not None and name != "paper_ppo" and "action_repeat" in meta:
        if int(meta["action_repeat"]) != int(action_repeat):
            raise CheckpointError(
                f"policy checkpoint {path} was trained with action_repeat={meta['action_repeat']}, "
                f"but {keys['action_repeat']}={action_repeat}"
            )
    _check_architecture(sd, path, stack)
    refuse_non_finite(sd, path)
    net = BetaActorCritic(in_frames=stack)
    net.load_state_dict(sd)
    net.meta = meta
    return net.to(device).eval()


def load_configured_policy(policy_cfg, env_cfg, device: str | torch.device = "cpu",
                           config_keys: dict[str, str] | None = None) -> tuple[BetaActorCritic, Path]:
    """(the policy `policy_cfg` names (`PolicyConfig`: a2c, paper_ppo or custom), its file or None),
    checked against the env (`EnvConfig`) it will drive: our checkpoints must match the env's
    action repeat; the paper's PPO may be driven at any. `config_keys`: as `load_policy`'s."""
    path = policy_cfg.checkpoint_path()
    if policy_cfg.name == "custom":
        from advrl.policy.custom import load_custom_policy

        return load_custom_policy(policy_cfg, env_cfg.frame_stack, device), path
    repeat = env_cfg.action_repeat if policy_cfg.name == "a2c" else None
    return load_policy(policy_cfg.name, path, device, action_repeat=repeat, frame_stack=env_cfg.frame_stack,
                       config_keys=config_keys), path


def policy_file_digests(policy_cfg) -> dict[str, str | None]:
    """The policy file's sha256 by name (a custom policy without `policy.checkpoint`: none)."""
    from advrl.io.digest import file_digests

    path = policy_cfg.checkpoint_path()
    return file_digests([path] if path is not None else [])
