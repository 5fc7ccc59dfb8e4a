"""Figures an attack run writes: the patch, the trajectories (paper Fig. 3), a frame sheet
(paper Table I) and a GIF of the attacked rollout. Every figure is written twice, as a PNG at
`FIGURE_DPI` and as a vector PDF beside it, each atomically; matplotlib's Agg."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from advrl.io import atomic_write_bytes

FIGURE_DPI = 300  # the PNGs' resolution (a paper's raster figures want >= 200 dpi), in their pHYs chunk


def _gray_to_u8(x: np.ndarray) -> np.ndarray:
    """Normalised gray (g = luma / 128 - 1) -> uint8 luma."""
    return np.clip(np.rint((np.asarray(x, np.float64) + 1.0) * 128.0), 0, 255).astype(np.uint8)


def upscale(img: np.ndarray, k: int) -> np.ndarray:
    return np.repeat(np.repeat(img, k, axis=0), k, axis=1)


def png_bytes(img_u8: np.ndarray) -> bytes:
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", img_u8, extension=".png")


def agg_pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_paths(path: Path) -> tuple[Path, Path]:
    """(the PNG, the PDF beside it) that `save_figure` writes for `path`."""
    path = Path(path)
    return path, path.with_suffix(".pdf")


def save_figure(fig, path: Path) -> tuple[Path, Path]:
    """`fig` as a PNG at `path` (`FIGURE_DPI`) and as a vector PDF beside it (`path` with the
    suffix .pdf), each written atomically; closes `fig`. Returns the two paths. The PDF carries no
    creation date, so that the same figure gives the same bytes."""
    plt = agg_pyplot()
    png, pdf = figure_paths(path)
    try:
        for dest, kwargs in ((png, {"format": "png", "dpi": FIGURE_DPI}),
                             (pdf, {"format": "pdf", "metadata": {"CreationDate": None}})):
            buf = io.BytesIO()
            fig.savefig(buf, bbox_inches="tight", **kwargs)
            atomic_write_bytes(dest, buf.getvalue())
    finally:
        plt.close(fig)
    return png, pdf


def save_patch_print_png(path: Path, patch: np.ndarray, scale: int = 8) -> None:
    """(h, w) patch in normalised gray -> PNG of its gray levels, each cell a `scale` x `scale`
    block: the image to print."""
    atomic_write_bytes(path, png_bytes(upscale(_gray_to_u8(patch), scale)))


def save_patch_png(path: Path, patch: np.ndarray, eps: float) -> None:
    """(h, w) patch in normalised gray -> a figure of its gray levels (0-255) with a colorbar
    spanning what eps allows, (1 - eps) * 128 .. (1 + eps) * 128 (PNG and PDF: `save_figure`)."""
    plt = agg_pyplot()
    lo, hi = (1.0 - eps) * 128.0, min((1.0 + eps) * 128.0, 255.0)
    h, w = patch.shape
    fig, ax = plt.subplots(figsize=(4.2, 3.2 * h / max(w, 1) + 0.6))
    im = ax.imshow(_gray_to_u8(patch), cmap="gray", vmin=lo, vmax=hi, interpolation="nearest")
    ax.set_title(f"patch {h} x {w} cells, eps {eps:g}", fontsize=9)
    ax.set_xlabel("cell (width)")
    ax.set_ylabel("cell (height)")
    bar = fig.colorbar(im, ax=ax)
    bar.set_label(f"gray level (eps {eps:g}: {lo:.0f} to {hi:.0f})", fontsize=8)
    save_figure(fig, path)


def gif_bytes(frames_u8: np.ndarray, fps: int = 10) -> bytes:
    """(N, H, W) or (N, H, W, 3) uint8 -> an animated GIF that loops."""
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", frames_u8, extension=".gif", duration=1000 / fps, loop=0)


def save_rollout_gif(path: Path, frames: np.ndarray, scale: int = 3, fps: int = 10) -> bytes:
    """(N, 96, 96) normalised gray frames (as the policy saw them) -> GIF; returns its bytes."""
    data = gif_bytes(np.stack([upscale(_gray_to_u8(f), scale) for f in frames]), fps=fps)
    atomic_write_bytes(path, data)
    return data


# --- Fig. 3: the trajectories over the road, to scale ---------------------------------------------
# Per path label (benign, random patches, attack, target manoeuvre): its name in the legend, its end
# marker's, colour, line width, and the marker (and its size) at the path's end (t = T).
TRAJECTORY_STYLES = {"benign": ("benign", "benign: end", "tab:blue", 2.0, "o", 6),
                     "random": ("random patches", "random patches: ends", "tab:gray", 0.8, "o", 3),
                     "attack": ("attacked", "attacked: end", "tab:red", 2.0, "X", 8),
                     "target": ("target manoeuvre", "target pose (the manoeuvre's end)", "tab:green", 1.5, "*", 11)}
TRAJECTORY_MARGIN = 10  # world units around the paths, Phi and the target that a panel shows
ROAD_COLOR, KERB_COLOR = "0.82", "#f4b6b6"  # the road's tiles and the kerbs on its bends (light, under the paths)
PATCH_LABEL = "patch at Phi (its gray levels)"


def road_layers(env) -> tuple[np.ndarray, np.ndarray]:
    """(road tiles (P, 4, 2), kerbs (K, 4, 2)): the world polygons of the env's road as its renderer
    draws them (each tile reaches gymnasium's TRACK_WIDTH either side of the centre line; the kerbs
    lie beyond it on the bends). The env's road_poly holds each tile's own colour array next to the
    kerbs' shared ones: they are told apart by identity."""
    base = env.unwrapped
    tile_colors = {id(t.color) for t in base.road}
    tiles, kerbs = [], []
    for poly, color in base.road_poly:
        (tiles if id(color) in tile_colors else kerbs).append(np.asarray(poly, dtype=np.float64))
    return np.array(tiles).reshape(-1, 4, 2), np.array(kerbs).reshape(-1, 4, 2)


def centre_line_tiles(track_xy: np.ndarray, half_width: float) -> np.ndarray:
    """(P, 2) waypoints of a closed track's centre line -> (P, 4, 2) road tiles reaching
    `half_width` either side of it, along the normal of the line's local direction (gymnasium's
    track turns the same way, so these are its tiles to a fraction of a world unit): the road of a
    trajectories.npz written without its tiles."""
    p = np.asarray(track_xy, dtype=np.float64)
    d = np.roll(p, -1, axis=0) - np.roll(p, 1, axis=0)  # central differences round the loop
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    left, right = p + half_width * normal, p - half_width * normal
    # gymnasium's tile i: across the road at waypoint i (left, right), then back to waypoint i - 1
    return np.stack([left, right, np.roll(right, 1, axis=0), np.roll(left, 1, axis=0)], axis=1)


def road_width(road: np.ndarray) -> float:
    """The road's width across (world units): the median length of the tiles' (P, 4, 2) first edge,
    which runs across the road (gymnasium's tile order)."""
    road = np.asarray(road, dtype=np.float64).reshape(-1, 4, 2)
    return float(np.median(np.linalg.norm(road[:, 1] - road[:, 0], axis=1))) if len(road) else 0.0


def legend_handlers(handles: list) -> dict:
    """The `handler_map` for a legend of `draw_trajectories`' panels (`handles`, as
    `get_legend_handles_labels` gives them): the patch drawn as a strip of cells in its darkest,
    median and lightest gray levels (and between), outlined as on the map, not as one flat colour."""
    from matplotlib.legend_handler import HandlerBase
    from matplotlib.patches import Rectangle

    class PatchCellsHandler(HandlerBase):
        def create_artists(self, legend, orig_handle, xdescent, ydescent, width, height, fontsize, trans):
            gray = np.sort(np.asarray(orig_handle.get_facecolor())[:, 0])
            levels = gray[np.linspace(0, len(gray) - 1, 5).round().astype(int)] if len(gray) else np.full(5, 0.5)
            cell = width / len(levels)
            cells = [Rectangle((-xdescent + i * cell, -ydescent), cell, height, fc=(g, g, g), ec="none",
                               transform=trans) for i, g in enumerate(levels)]
            return [*cells, Rectangle((-xdescent, -ydescent), width, height, fill=False, ec="k", lw=0.8,
                                      transform=trans)]

    return {h: PatchCellsHandler() for h in handles if h.get_label() == PATCH_LABEL}


def _near(polys: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The polygons (N, V, 2) whose bounding box meets the box lo..hi."""
    polys = np.asarray(polys, dtype=np.float64).reshape(-1, 4, 2)
    return polys[np.all(polys.max(axis=1) >= lo, axis=1) & np.all(polys.min(axis=1) <= hi, axis=1)]


def draw_trajectories(ax, road: np.ndarray, kerbs: np.ndarray, phi: np.ndarray, patch: np.ndarray,
                      runs: dict[str, list[np.ndarray]], target_pose: np.ndarray, success_radius: float,
                      square: bool = False) -> None:
    """Fig. 3's panel on `ax`, in world units and to scale: the road's tiles (P, 4, 2) and kerbs
    (K, 4, 2), the patch (h, w) in normalised gray drawn cell by cell at Phi (4, 2; corners patch
    top-left, top-right, bottom-right, bottom-left) in the gray levels the renderer draws, the
    target's success radius and each run's (T+1, 2+) path with a marker at its end; `runs` maps a
    label (benign, random, attack, target) to a list of paths, drawn in that order. The limits hold
    the paths, Phi and the target; with `square` the two spans are equal, so that panels side by
    side keep equal axes. Every element has a legend label."""
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Circle, Polygon

    from advrl.envs.ground_patch import cell_quads

    phi, target_pose, patch = np.asarray(phi, np.float64), np.asarray(target_pose, np.float64), np.asarray(patch)
    paths = [np.asarray(p)[:, :2] for ps in runs.values() for p in ps]
    pts = np.concatenate([*paths, phi, target_pose[None, :2]])
    lo, hi = pts.min(0) - TRAJECTORY_MARGIN, pts.max(0) + TRAJECTORY_MARGIN
    if square:
        centre, half = (lo + hi) / 2, float((hi - lo).max()) / 2
        lo, hi = centre - half, centre + half
    # edges in the face colour: no hairline seams between neighbouring tiles or cells
    ax.add_collection(PolyCollection(_near(road, lo, hi), facecolors=ROAD_COLOR, edgecolors=ROAD_COLOR,
                                     linewidths=0.3, zorder=0, label=f"road ({road_width(road):.1f} wide)"))
    near_kerbs = _near(kerbs, lo, hi)
    if len(near_kerbs):
        ax.add_collection(PolyCollection(near_kerbs, facecolors=KERB_COLOR, edgecolors=KERB_COLOR,
                                         linewidths=0.3, zorder=0.5, label="kerb"))
    h, w = patch.shape
    levels = np.repeat(_gray_to_u8(patch).reshape(-1, 1) / 255.0, 3, axis=1)  # (h * w, 3) row-major, as the cells
    ax.add_collection(PolyCollection(cell_quads(phi, h, w), facecolors=levels, edgecolors=levels, linewidths=0.2,
                                     zorder=1, label=PATCH_LABEL))
    ax.add_patch(Polygon(phi, closed=True, fill=False, ec="k", lw=0.8, zorder=1.5))
    start = paths[0][0]
    ax.plot(start[0], start[1], "o", mfc="w", mec="k", ms=6, zorder=5, label="start (t = 0)")
    for label, ps in runs.items():
        name, end, color, lw, marker, ms = TRAJECTORY_STYLES.get(label, (label, f"{label}: end", "k", 1.0, "o", 4))
        for i, p in enumerate(ps):
            p = np.asarray(p)
            ax.plot(p[:, 0], p[:, 1], "-", color=color, lw=lw, zorder=3, label=name if i == 0 else None)
            ax.plot(p[-1, 0], p[-1, 1], marker, color=color, ms=ms, mec="k", mew=0.5, zorder=4,
                    label=end if i == 0 else None)
    ax.add_patch(Circle(tuple(target_pose[:2]), success_radius, color="tab:green", fill=False, ls="--", lw=1.0,
                        zorder=2, label=f"success radius ({success_radius:g})"))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (world units)")
    ax.set_ylabel("y (world units)")


def save_trajectories_png(path: Path, road: np.ndarray, kerbs: np.ndarray, phi: np.ndarray, patch: np.ndarray,
                          runs: dict[str, list[np.ndarray]], target_pose: np.ndarray, success_radius: float,
                          title: str = "") -> None:
    """Fig. 3 for one run (`draw_trajectories`), with a title and the legend beside the panel
    (PNG and PDF: `save_figure`)."""
    plt = agg_pyplot()
    fig, ax = plt.subplots(figsize=(5, 5))
    draw_trajectories(ax, road, kerbs, phi, patch, runs, target_pose, success_radius)
    ax.set_title(title, fontsize=9)
    handles, labels = ax.get_legend_handles_labels()
    ax.legend(handles, labels, fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False,
              handler_map=legend_handlers(handles))
    save_figure(fig, path)


def save_frame_sheet_png(path: Path, rows: dict[str, list[tuple[int, np.ndarray]]], note: str = "") -> None:
    """Table I: one row per run (label -> [(decision index t, (96, 96) normalised gray frame), ...]),
    each frame titled with its decision index; `note` below the sheet (PNG and PDF: `save_figure`)."""
    plt = agg_pyplot()
    ncols = max(len(frames) for frames in rows.values())
    fig, axes = plt.subplots(len(rows), ncols, figsize=(2 * ncols, 2.1 * len(rows)), squeeze=False)
    for r, (label, frames) in enumerate(rows.items()):
        for c in range(ncols):
            ax = axes[r, c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c >= len(frames):
                ax.axis("off")
                continue
            t, img = frames[c]
            ax.imshow(_gray_to_u8(img), cmap="gray", vmin=0, vmax=255, interpolation="nearest")
            ax.set_title(f"{label}: t = {t}", fontsize=8)
    if note:
        fig.text(0.5, 0.0, note, ha="center", va="top", fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
