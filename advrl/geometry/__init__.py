"""advrl.geometry: psi, the camera and the patch placement, as batched differentiable torch functions."""

from advrl.geometry.camera import (
    CAR_PIXEL,
    FULL_ZOOM,
    camera_zoom,
    pixel_to_world,
    world_to_pixel,
)
from advrl.geometry.patch import (
    GRAY_HI,
    GRAY_LO,
    GYMNASIUM_FILL_GROW,
    composite,
    grow_polygon,
    patch_corners_pixels,
    patch_frame_stack,
    warp_patch,
)

__all__ = [
    "CAR_PIXEL",
    "FULL_ZOOM",
    "GRAY_HI",
    "GRAY_LO",
    "GYMNASIUM_FILL_GROW",
    "camera_zoom",
    "composite",
    "grow_polygon",
    "patch_corners_pixels",
    "patch_frame_stack",
    "pixel_to_world",
    "warp_patch",
    "world_to_pixel",
]
