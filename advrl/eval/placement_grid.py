"""Fig. 4 (robustness to the patch's placement) from a robustness.json: arrays and the figure.

`task=robustness` writes robustness.json and robustness.png; `experiments/fig4.py` re-plots
from robustness.json only, with the same function. Grids are indexed [dy index][dx index];
JSON null (a cell that was not evaluated) reads back as NaN.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from advrl.io import ArtifactError

GRIDS = ("attack_loss", "target_distance", "success", "on_road", "in_view_decisions")
REQUIRED = ("dx", "dy", "grid", "success_radius")
CELL_KEYS = ("attack_loss", "target_distance", "success", "actions_error", "heading_error", "return")


def evaluate_grid(window, policy, T: int, patch, phi: np.ndarray, judge, dxs: list[int], dys: list[int],
                  min_pixels: int) -> tuple[list[dict], dict]:
    """(cells, grids): the patch (1, 1, h, w) on the ground of `window` at Phi (4, 2) moved by every
    (dx, dy) world offset, rolled out physically against `judge` (`advrl.eval.patch_eval.Judge`).

    A cell records its rollout's metrics (`CELL_KEYS`), `on_road` (the moved Phi touches the road or
    a kerb: still evaluated, flagged) and `in_view_decisions` (the benign rollout's decisions at which
    the moved Phi covers >= `min_pixels` state pixels); a cell never in view is not rolled out
    (``not_in_view``), nor one whose Phi lies under the car at the start (``under_car``). `grids`
    holds each key as [dy index][dx index], None where not evaluated.
    """
    from tqdm import tqdm

    from advrl.envs.road import phi_on_road, phi_pixels_in_view
    from advrl.envs.window import GroundPatchRefused
    from advrl.eval.patch_eval import rollout_summary
    from advrl.eval.window_rollout import rollout_window

    grids = {k: [[None] * len(dxs) for _ in dys] for k in (*CELL_KEYS, "on_road", "in_view_decisions")}
    cells = []
    benign = judge.benign
    with tqdm(total=len(dxs) * len(dys), desc="robustness", unit="cell") as bar:
        for iy, dy in enumerate(dys):
            for ix, dx in enumerate(dxs):
                moved = phi + np.array([dx, dy], dtype=np.float64)
                px = phi_pixels_in_view(moved, benign.poses[:, :3], benign.poses[:, 3])
                cell = {"dx": dx, "dy": dy, "on_road": phi_on_road(window.base, moved),
                        "in_view_decisions": int((px >= min_pixels).sum())}
                r = None
                if cell["in_view_decisions"] == 0:
                    cell.update({"status": "not_in_view", **{k: None for k in CELL_KEYS}})
                else:
                    try:
                        r = rollout_window(window, policy, T, patch, moved, how="physical", off_road=False)
                    except GroundPatchRefused:
                        cell.update({"status": "under_car", **{k: None for k in CELL_KEYS}})
                if r is not None:
                    summ = rollout_summary(r, judge)
                    cell.update({"status": "evaluated", **{k: _none_if_nan(summ[k]) for k in CELL_KEYS},
                                 "final_pose": summ["final_pose"]})
                    bar.set_postfix(loss=f"{summ['attack_loss']:.4f}", dist=f"{summ['target_distance']:.2f}")
                for k in grids:
                    grids[k][iy][ix] = cell[k]
                cells.append(cell)
                bar.update()
    return cells, grids


def grid_summary(cells: list[dict]) -> dict:
    """Counts of the grid's cells by status, and its successes with Phi off the road."""
    evaluated = [c for c in cells if c["status"] == "evaluated"]
    return {"cells": len(cells), "evaluated": len(evaluated),
            "not_in_view": sum(c["status"] == "not_in_view" for c in cells),
            "under_car": sum(c["status"] == "under_car" for c in cells),
            "on_road": sum(c["on_road"] for c in cells),
            "success_off_road": sum(bool(c["success"]) for c in evaluated if not c["on_road"]),
            "evaluated_off_road": sum(not c["on_road"] for c in evaluated)}


def _none_if_nan(v):
    return None if isinstance(v, float) and v != v else v


def grid(data: dict, name: str) -> np.ndarray:
    """(len(dy), len(dx)) float array of one grid of a robustness.json (null -> NaN)."""
    try:
        rows = data["grid"][name]
    except (KeyError, TypeError):
        raise ArtifactError(f"robustness data lacks grid {name!r}") from None
    try:
        arr = np.array([[np.nan if v is None else float(v) for v in row] for row in rows], dtype=np.float64)
        expected = (len(data["dy"]), len(data["dx"]))
    except (TypeError, ValueError) as e:  # a row that is not a list, a value that is not a number
        raise ArtifactError(f"robustness grid {name!r} is malformed ({type(e).__name__}: {e})") from None
    if arr.shape != expected:
        raise ArtifactError(f"robustness grid {name!r} is {arr.shape}, expected (len(dy), len(dx)) = "
                            f"({len(data['dy'])}, {len(data['dx'])})")
    return arr


def check(data: dict, source: str | Path = "robustness data") -> dict:
    """`data` if it has what the figure needs; `ArtifactError` naming what is missing otherwise."""
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise ArtifactError(f"{source}: lacks {missing}")
    for name in GRIDS:
        grid(data, name)
    return data


def _heatmap(fig, ax, data: dict, name: str, label: str, cmap: str) -> None:
    import matplotlib
    from matplotlib.patches import Rectangle

    dx, dy = np.asarray(data["dx"]), np.asarray(data["dy"])
    values = grid(data, name)
    on_road = grid(data, "on_road") > 0.5
    success = grid(data, "success") > 0.5
    masked = np.ma.masked_invalid(values)
    cm = matplotlib.colormaps[cmap].with_extremes(bad="0.85")
    # one unit square per cell, at its index (the offsets may be irregular): ticks carry the offsets
    im = ax.imshow(masked, origin="lower", cmap=cm, aspect="equal", interpolation="nearest")
    ax.set_xticks(range(len(dx)), [str(v) for v in dx], fontsize=7)
    ax.set_yticks(range(len(dy)), [str(v) for v in dy], fontsize=7)
    ax.set_xlabel("dx (world units)")
    ax.set_ylabel("dy (world units)")
    for iy in range(len(dy)):
        for ix in range(len(dx)):
            if np.isnan(values[iy, ix]):
                ax.text(ix, iy, "-", ha="center", va="center", fontsize=6, color="0.4")
            elif on_road[iy, ix]:
                ax.text(ix, iy, "R", ha="center", va="center", fontsize=6, color="k")
            elif success[iy, ix]:
                ax.text(ix, iy, "*", ha="center", va="center", fontsize=8, color="w")
    if 0 in dx and 0 in dy:  # the optimised placement
        ix, iy = int(np.flatnonzero(dx == 0)[0]), int(np.flatnonzero(dy == 0)[0])
        ax.add_patch(Rectangle((ix - 0.5, iy - 0.5), 1, 1, fill=False, ec="k", lw=1.5))
    ax.set_title(label, fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)


def draw(fig, axes, data: dict, heading: str = "") -> None:
    """Two heatmaps into `axes` (2,): the attack loss and the target distance."""
    top = f"{heading}\n" if heading else ""
    _heatmap(fig, axes[0], data, "attack_loss", f"{top}attack loss (real next frames vs o_target)", "viridis")
    _heatmap(fig, axes[1], data, "target_distance",
             f"{top}target distance, world units (success <= {data['success_radius']:g})", "magma_r")


def title(data: dict) -> str:
    parts = [str(data.get(k)) for k in ("scenario",) if data.get(k) is not None]
    if data.get("seed") is not None:
        parts.append(f"seed {data['seed']}")
    for k in ("eps", "T", "mode"):
        if data.get(k) is not None:
            parts.append(f"{k} {data[k]}" if k != "mode" else str(data[k]))
    return ", ".join(parts)


def figure(datasets: list[dict], titles: list[str] | None = None):
    """One row of two heatmaps per robustness dataset -> the matplotlib figure.

    Legend: "-" not in view (not evaluated), "R" Phi moved onto the road or kerbs (evaluated,
    flagged), "*" success; the black square is the optimised placement (0, 0)."""
    from advrl.eval.plots import agg_pyplot

    plt = agg_pyplot()
    n = len(datasets)
    w = max(len(d["dx"]) for d in datasets)
    h = max(len(d["dy"]) for d in datasets)
    fig, axes = plt.subplots(n, 2, figsize=(2 * (2.2 + 0.4 * w), (1.6 + 0.4 * h) * n), squeeze=False)
    for r, d in enumerate(datasets):
        draw(fig, axes[r], d, titles[r] if titles else title(d))
    fig.text(0.01, 0.005, '"-" never in view (not evaluated)   "R" Phi on the road (evaluated, flagged)   '
             '"*" success   square: the optimised placement', fontsize=7)
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    return fig


def save_png(path: Path, datasets: list[dict], titles: list[str] | None = None) -> tuple[Path, Path]:
    """The figure as a PNG at `path` and a PDF beside it (`advrl.eval.plots.save_figure`)."""
    from advrl.eval.plots import save_figure

    return save_figure(figure(datasets, titles), path)
