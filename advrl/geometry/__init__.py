"""advrl.geometry: psi, the camera and the patch placement, as batched differentiable torch functions.

The names below are loaded on first use (PEP 562), so that importing `advrl.geometry.camera`
(what the renderers do, for the zoom) does not import `advrl.geometry.patch` and its torch and
kornia.
"""

from __future__ import annotations

import importlib

_HOMES = {
    "CAR_PIXEL": "camera",
    "FULL_ZOOM": "camera",
    "camera_zoom": "camera",
    "pixel_to_world": "camera",
    "world_to_pixel": "camera",
    "GRAY_HI": "gray",
    "GRAY_LO": "gray",
    "GYMNASIUM_FILL_GROW": "patch",
    "composite": "patch",
    "grow_polygon": "patch",
    "patch_corners_pixels": "patch",
    "patch_frame_stack": "patch",
    "warp_patch": "patch",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name in _HOMES:
        return getattr(importlib.import_module(f"advrl.geometry.{_HOMES[name]}"), name)
    raise AttributeError(f"module 'advrl.geometry' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOMES))
