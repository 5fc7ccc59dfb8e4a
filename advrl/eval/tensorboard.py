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
    """(hparams, final metrics) of an attack run (`cfg`: the typed `Config`), flat, for `add_run_hparams`."""
    import functools

    def value(key):
        v = functools.reduce(getattr, key.split("."), cfg)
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


def to_unit(x):
    """Normalised gray -> [0, 1] for TensorBoard images."""
    return ((x.detach().float().cpu() + 1.0) / 2.0).clamp(0, 1)


def attack_writer(logger, run_dir):
    """The attack's `SummaryWriter` under the run directory (`logger`: the `logger` group), or None."""
    if not logger.tensorboard:
        return None
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(run_dir / logger.subdir))


def iteration_logger(writer, log_every: int):
    """`optimise_patch`'s ``on_iteration``: the loss and mean steering every iteration, the patch
    every `log_every` (None without a writer)."""
    if writer is None:
        return None

    def on_iteration(it: int, rec, patch) -> None:
        writer.add_scalar("attack/loss", rec.loss, it)
        writer.add_scalar("attack/steer_mean", float(rec.actions[:, 0].mean()), it)
        if it % log_every == 0:
            writer.add_image("attack/patch", to_unit(patch[0]), it)

    return on_iteration


def add_attack_result(writer, cfg, setup, attacked, metrics: dict, step: int) -> None:
    """The attacked rollout as a video, its real next frames and the target frame at the world
    model's resolution, the run's hparams with its final metrics; closes `writer`."""
    import torch

    from advrl.eval.plots import _gray_to_u8

    add_gif_video(writer, "attack/rollout", np.stack([_gray_to_u8(f) for f in attacked.patched]), step)
    with torch.no_grad():
        real = setup.world.to_model(torch.as_tensor(attacked.frames[1:], dtype=torch.float32))
    writer.add_images("attack/real_next_frames", to_unit(real[:, None]), step)
    writer.add_image("attack/target", to_unit(setup.target_frame[None]), step)
    add_run_hparams(writer, *attack_hparams(cfg, metrics), step)
    writer.close()
