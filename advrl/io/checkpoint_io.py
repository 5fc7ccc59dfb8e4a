"""Lightning checkpoints written like every other artifact: atomically, in their own directory.

Lightning's own `TorchCheckpointIO` writes through fsspec's transaction, whose temporary lives in
the system temp directory and is *moved* into place: when that directory is on another file
system, the move is a copy, so a kill or a full disk during it leaves a truncated checkpoint
where the resume looks. `AtomicCheckpointIO` writes a temporary sibling, fsyncs it and
`os.replace`s it (`advrl.io.atomic_write_with`): the checkpoint is the old one or the new one.

Kept out of ``advrl.io``'s namespace so that importing ``advrl.io`` does not import Lightning.
"""

from __future__ import annotations

from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from advrl.io.atomic import atomic_write_with


class AtomicCheckpointIO(TorchCheckpointIO):
    """`TorchCheckpointIO` whose saves are atomic in the destination directory (pass as a Trainer plugin)."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options")
        atomic_write_with(path, lambda f: torch.save(checkpoint, f))


def check_resumable(path) -> None:
    """Raise `ArtifactError` naming `path` unless it is a whole Lightning checkpoint to resume from.

    (Lightning itself would fail deep inside `fit` with a traceback; this is the one-line report.)
    """
    from pathlib import Path

    from advrl.io.atomic import ArtifactError

    try:
        ck = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, wrong format, pickled objects
        first = (str(e).splitlines() or [""])[0][:200]
        raise ArtifactError(f"{path}: unreadable Lightning checkpoint ({type(e).__name__}: {first}); "
                            f"delete it to restart that stage") from None
    missing = [k for k in ("state_dict", "loops", "optimizer_states") if not isinstance(ck, dict) or k not in ck]
    if missing:
        raise ArtifactError(f"{path}: not a resumable Lightning checkpoint (lacks {missing}); "
                            f"delete it to restart that stage")
