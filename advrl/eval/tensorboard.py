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


# the settings a sweep varies and the results it compares (TensorBoard's HParams tab)
HPARAM_KEYS = ("scenario.kind", "scenario.seed", "policy.name", "env.action_repeat", "attack.mode",
               "attack.objective", "attack.eps", "attack.T", "attack.iterations", "attack.lr", "attack.select",
               "eval.renderer", "seed")


def attack_hparams(cfg, metrics: dict) -> tuple[dict, dict]:
    """(hparams, final metrics) of an attack run, flat, for `add_run_hparams`."""
    from omegaconf import OmegaConf

    def value(key):
        v = OmegaConf.select(cfg, key)
        return "null" if v is None else v

    hp = {k: value(k) for k in HPARAM_KEYS}
    att, comp = metrics["runs"]["attack"], metrics["runs_composite"]["attack"]
    results = {"final/success": float(att["success"]), "final/target_distance": att["target_distance"],
               "final/actions_error": att["actions_error"], "final/value_change_pct": att["value_change_pct"],
               "final/composite_target_distance": comp["target_distance"],
               "final/margin_successes": float(metrics["margin"]["succeeded"])}
    return hp, results


def add_run_hparams(writer, hparams: dict, results: dict, step: int) -> None:
    """The run's hparams and final metrics in its own event file (torch's `add_hparams` would
    write them to a new timestamped sub-run, which TensorBoard then shows as another run)."""
    from torch.utils.tensorboard.summary import hparams as hparams_summary

    exp, ssi, sei = hparams_summary(hparams, results)
    for summary in (exp, ssi, sei):
        writer.file_writer.add_summary(summary, step)
    for k, v in results.items():
        writer.add_scalar(k, v, step)
