"""Figures an attack run writes: the patch, the trajectories (paper Fig. 3), a frame sheet
(paper Table I) and a GIF of the attacked rollout. All written atomically; matplotlib's Agg."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from advrl.io import atomic_write_bytes


def _gray_to_u8(x: np.ndarray) -> np.ndarray:
    """Normalised gray (g = luma / 128 - 1) -> uint8 luma."""
    return np.clip(np.rint((np.asarray(x, np.float64) + 1.0) * 128.0), 0, 255).astype(np.uint8)


def upscale(img: np.ndarray, k: int) -> np.ndarray:
    return np.repeat(np.repeat(img, k, axis=0), k, axis=1)


def png_bytes(img_u8: np.ndarray) -> bytes:
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", img_u8, extension=".png")


def save_patch_print_png(path: Path, patch: np.ndarray, scale: int = 8) -> None:
    """(h, w) patch in normalised gray -> PNG of its gray levels, each cell a `scale` x `scale`
    block: the image to print."""
    atomic_write_bytes(path, png_bytes(upscale(_gray_to_u8(patch), scale)))


def save_patch_png(path: Path, patch: np.ndarray, eps: float) -> None:
    """(h, w) patch in normalised gray -> a figure of its gray levels (0-255) with a colorbar
    spanning what eps allows, (1 - eps) * 128 .. (1 + eps) * 128."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lo, hi = (1.0 - eps) * 128.0, min((1.0 + eps) * 128.0, 255.0)
    h, w = patch.shape
    fig, ax = plt.subplots(figsize=(4.2, 3.2 * h / max(w, 1) + 0.6), dpi=120)
    im = ax.imshow(_gray_to_u8(patch), cmap="gray", vmin=lo, vmax=hi, interpolation="nearest")
    ax.set_title(f"patch {h} x {w} cells, eps {eps:g}", fontsize=9)
    ax.set_xlabel("cell (width)")
    ax.set_ylabel("cell (height)")
    bar = fig.colorbar(im, ax=ax)
    bar.set_label(f"gray level (eps {eps:g}: {lo:.0f} to {hi:.0f})", fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def gif_bytes(frames_u8: np.ndarray, fps: int = 10) -> bytes:
    """(N, H, W) or (N, H, W, 3) uint8 -> an animated GIF that loops."""
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", frames_u8, extension=".gif", duration=1000 / fps, loop=0)


def save_rollout_gif(path: Path, frames: np.ndarray, scale: int = 3, fps: int = 10) -> bytes:
    """(N, 96, 96) normalised gray frames (as the policy saw them) -> GIF; returns its bytes."""
    data = gif_bytes(np.stack([upscale(_gray_to_u8(f), scale) for f in frames]), fps=fps)
    atomic_write_bytes(path, data)
    return data


# Fig. 3's colour and line width per path label (benign, random patches, attack, target manoeuvre).
TRAJECTORY_STYLES = {"benign": ("tab:blue", 2.0), "random": ("tab:gray", 0.8), "attack": ("tab:red", 2.0),
                     "target": ("tab:green", 1.5)}
TRAJECTORY_MARGIN = 15  # world units around the paths, Phi and the target that a panel shows
ROAD_MARGIN = 30  # world units beyond the panel within which road centre points are drawn


def draw_trajectories(ax, track_xy: np.ndarray, phi: np.ndarray, runs: dict[str, list[np.ndarray]],
                      target_xy: np.ndarray, success_radius: float, square: bool = False) -> None:
    """Fig. 3's panel on `ax`: the road centre line, Phi, the target's success radius and each run's
    (T+1, 2+) path, `runs` mapping a label (benign, random, attack, target manoeuvre) to a list of
    paths (drawn in that order). The limits hold the paths, Phi and the target; with `square` the
    two spans are equal, so that panels side by side keep equal axes."""
    import matplotlib.pyplot as plt

    track_xy, phi, target_xy = np.asarray(track_xy), np.asarray(phi), np.asarray(target_xy)
    pts = np.concatenate([np.asarray(p)[:, :2] for paths in runs.values() for p in paths] + [phi, target_xy[None, :2]])
    lo, hi = pts.min(0) - TRAJECTORY_MARGIN, pts.max(0) + TRAJECTORY_MARGIN
    near = np.all((track_xy >= lo - ROAD_MARGIN) & (track_xy <= hi + ROAD_MARGIN), axis=1)
    ax.plot(track_xy[near, 0], track_xy[near, 1], ".", color="0.6", ms=2, label="road centre")
    ax.fill(*np.r_[phi, phi[:1]].T, color="0.45", alpha=0.6, label="patch Phi")
    for label, paths in runs.items():
        color, lw = TRAJECTORY_STYLES.get(label, ("k", 1.0))
        for i, p in enumerate(paths):
            p = np.asarray(p)
            ax.plot(p[:, 0], p[:, 1], "-", color=color, lw=lw, label=label if i == 0 else None)
            ax.plot(p[-1, 0], p[-1, 1], "o", color=color, ms=3)
    ax.add_patch(plt.Circle(tuple(target_xy[:2]), success_radius, color="tab:green", fill=False, ls="--",
                            label="success radius"))
    if square:
        centre, half = (lo + hi) / 2, float((hi - lo).max()) / 2
        lo, hi = centre - half, centre + half
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")


def save_trajectories_png(path: Path, track_xy: np.ndarray, phi: np.ndarray, runs: dict[str, list[np.ndarray]],
                          target_xy: np.ndarray, success_radius: float, title: str = "") -> None:
    """Fig. 3 for one run (`draw_trajectories`), with axis labels, a title and the legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 5), dpi=120)
    draw_trajectories(ax, track_xy, phi, runs, target_xy, success_radius)
    ax.set_xlabel("world x (units)")
    ax.set_ylabel("world y (units)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="best")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def save_frame_sheet_png(path: Path, rows: dict[str, tuple[np.ndarray, np.ndarray]], scale: int = 2) -> None:
    """Table I: one row per run (label -> (start frame, end frame)), normalised gray frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 2, figsize=(4, 2 * len(rows)), dpi=100, squeeze=False)
    for r, (label, (start, end)) in enumerate(rows.items()):
        for c, (img, name) in enumerate(((start, "start"), (end, "end"))):
            ax = axes[r, c]
            ax.imshow(_gray_to_u8(img), cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{label}: {name}", fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
