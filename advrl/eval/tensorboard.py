"""TensorBoard helpers: the attack's writer, its hparams with its final metrics, a GIF video
summary (where a run logs, and the trainings' Lightning logger: `advrl.utils.tensorboard`).

torch's `SummaryWriter.add_video` needs `moviepy.editor`, which moviepy 2 removed; with
moviepy 2 it prints a line and writes nothing. A TensorBoard video is an image summary whose
encoded bytes are a GIF, which we encode with imageio and write ourselves.
"""

from __future__ import annotations

import numpy as np
from tensorboard.compat.proto.summary_pb2 import Summary

from advrl.config import dotted_leaves
from advrl.eval.plots import gif_bytes
from advrl.utils.tensorboard import tensorboard_dir


def add_gif_video(writer, tag: str, frames_u8: np.ndarray, step: int, fps: int = 10) -> None:
    """frames (N, H, W) or (N, H, W, 3) uint8 -> a video (animated image) summary."""
    frames_u8 = np.asarray(frames_u8, dtype=np.uint8)
    n, h, w = frames_u8.shape[:3]
    c = 1 if frames_u8.ndim == 3 else frames_u8.shape[3]
    image = Summary.Image(height=h, width=w, colorspace=c, encoded_image_string=gif_bytes(frames_u8, fps))
    writer.file_writer.add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)


# The settings an attack run's hparams hold (TensorBoard's HParams tab): every key of these groups
# that can change the result (the digest's inert and input-file keys left out, advrl/io/digest.py) ...
HPARAM_GROUPS = ("attack", "scenario", "eval")
# ... these keys of the others ...
HPARAM_KEYS = ("seed", "policy.name", "env.action_repeat", "env.renderer")
# ... less what the attack does not read (the policy evaluation's episode seeds, and the settings of
# the methods it does not run: `advrl.config.schema.MODE_SETTINGS`).
NOT_ATTACK_KEYS = ("eval.seeds",)


def _hparam(v):
    """A value as TensorBoard's hparams take it: numbers, strings and bools as they are, None as
    "null", lists (attack.patch_hw) as their text."""
    if v is None:
        return "null"
    return v if isinstance(v, (bool, int, float, str)) else str(v)


def attack_hparams(cfg, metrics: dict) -> tuple[dict, dict]:
    """(hparams, final metrics) of an attack run (`cfg`: the typed `Config`; `metrics`: its
    metrics.json), flat, for `add_run_hparams`.

    The hparams: the settings `HPARAM_GROUPS` and `HPARAM_KEYS` name, each only where the run's
    methods read it (`AttackConfig.reads`: attack.queries and attack.search only with a
    search, attack.ensemble only under attack.mode=ensemble, ...).

    The final metrics: the patch judged physically (success, distance to the target, actions error,
    value change), through the composite, the random patches' success rate and distance, the margin
    cases, and with `eval.robust` the held-out conditions' success rate with the patch and without
    it (their own benign rollouts) and the median distance (left out when eval.robust.conditions=0)."""
    from advrl.io.digest import INERT_KEYS, INPUT_KEYS

    config = cfg.as_dict()
    values = {}
    for group in HPARAM_GROUPS:
        values.update(dotted_leaves(config[group], group))
    for key in HPARAM_KEYS:
        node = config
        for part in key.split("."):
            node = node[part]
        values[key] = node
    left_out = (*INERT_KEYS, *INPUT_KEYS, *NOT_ATTACK_KEYS)
    hp = {k: _hparam(v) for k, v in values.items()
          if not any(k == o or k.startswith(o + ".") for o in left_out) and cfg.attack.reads(k)}
    att, rand, comp = metrics["runs"]["attack"], metrics["runs"]["random"], metrics["runs_composite"]["attack"]
    margin = metrics["margin"]
    results = {"final/success": float(att["success"]), "final/target_distance": att["target_distance"],
               "final/actions_error": att["actions_error"], "final/value_change_pct": att["value_change_pct"],
               "final/composite_success": float(comp["success"]),
               "final/composite_target_distance": comp["target_distance"],
               "final/random_success_rate": rand["success_rate"],
               "final/random_target_distance": rand["target_distance"],
               "final/margin_successes": float(margin["succeeded"]), "final/margin_cases": float(margin["n"])}
    if margin["n"]:
        results["final/margin_success_rate"] = margin["succeeded"] / margin["n"]
    robust = metrics.get("robust")
    if robust:
        results.update({"final/heldout_success_rate": robust["success_rate"],
                        "final/heldout_no_patch_success_rate": robust["benign_succeeded"] / robust["n"],
                        "final/heldout_median_distance": robust["median_distance"],
                        "final/heldout_conditions": float(robust["n"])})
    return hp, {k: float(v) for k, v in results.items()}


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
    """The attack's `SummaryWriter` in `tensorboard_dir(run_dir, logger.subdir)` (`logger`: the
    `logger` group), or None."""
    if not logger.tensorboard:
        return None
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(tensorboard_dir(run_dir, logger.subdir)))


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
