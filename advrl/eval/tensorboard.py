"""TensorBoard helpers: a GIF video summary without moviepy.

torch's `SummaryWriter.add_video` needs `moviepy.editor`, which moviepy 2 removed; with
moviepy 2 it prints a line and writes nothing. A TensorBoard video is an image summary whose
encoded bytes are a GIF, which we encode with imageio and write ourselves.
"""

from __future__ import annotations

import numpy as np
from tensorboard.compat.proto.summary_pb2 import Summary

from advrl.eval.plots import gif_bytes


def add_gif_video(writer, tag: str, frames_u8: np.ndarray, step: int, fps: int = 10) -> None:
    """frames (N, H, W) or (N, H, W, 3) uint8 -> a video (animated image) summary."""
    frames_u8 = np.asarray(frames_u8, dtype=np.uint8)
    n, h, w = frames_u8.shape[:3]
    c = 1 if frames_u8.ndim == 3 else frames_u8.shape[3]
    image = Summary.Image(height=h, width=w, colorspace=c, encoded_image_string=gif_bytes(frames_u8, fps))
    writer.file_writer.add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)
