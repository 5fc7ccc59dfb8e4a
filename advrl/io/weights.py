"""Weights refused at load when they hold NaN or inf (what a diverged training saves).

A non-finite weight does not fail where it is loaded: it fails later and far away (the
renderer's `ValueError` on a NaN action, a segfault inside `loss.backward()`), so every loader of
weights checks its state dict here and names the file and the first bad tensor.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

from advrl.io.atomic import ArtifactError


def refuse_non_finite(state_dict: Mapping, path: str | os.PathLike) -> None:
    """Raise `ArtifactError` naming `path` and the tensor unless every floating tensor is finite."""
    for name, tensor in state_dict.items():
        if not (hasattr(tensor, "is_floating_point") and tensor.is_floating_point()):
            continue
        finite = tensor.isfinite()
        if not bool(finite.all()):
            bad = int((~finite).sum())
            raise ArtifactError(f"{path}: tensor {name!r} holds {bad} non-finite value(s) (NaN or inf) of "
                                f"{tensor.numel()}: refused (a diverged training?); retrain or use another file")
