"""Time one `patch_frame_stack` forward + backward (psi + warp + composite of a K-frame stack),
and the attack's own placement paths against the full-frame torch ones they replace.

Run: .venv/bin/python benchmarks/bench_geometry.py [--threads 2] [--device cpu] [--repeats 50]

Prints the median and best wall time of one forward+backward (gradients wrt the patch and the
poses) for B=1, K=4 and B=25, K=4 (the paper's T=25 attack horizon), float32, 96x96 frames,
the paper's 25x30 patch. Then, as ratios measured in the same run: one frame patched without
gradient as the attack's simulator pass does it (`PatchGrids` + `sample_framed` +
`composite_window`) against `patch_corners_pixels` + `warp_patch` + `composite`; and 28 frames
patched at known poses with the gradient to the patch (pass 2) in the window against the full
frame.
"""

from __future__ import annotations

import argparse
import shlex
import statistics
import sys
import time

import torch

from advrl.geometry import patch_frame_stack
from advrl.geometry.patch import (
    PatchGrids,
    composite,
    composite_window,
    frame_patch,
    patch_corners_pixels,
    sample_framed,
    warp_patch,
)

RECT = [[145.0, 90.0], [130.0, 90.0], [130.0, 72.0], [145.0, 72.0]]


def _timed(fn, repeats: int, warmup: int = 5) -> list[float]:
    samples = []
    for i in range(warmup + repeats):
        t0 = time.perf_counter()
        fn()
        if i >= warmup:
            samples.append(time.perf_counter() - t0)
    return samples


def bench_placement(repeats: int) -> None:
    """The attack's placement paths (CPU) against the full-frame torch functions, one run."""
    rng = torch.Generator().manual_seed(1)
    rect = torch.tensor(RECT)
    n = 28
    poses = torch.stack([torch.full((n,), 137.5), torch.linspace(55, 70, n), torch.linspace(-0.2, 0.2, n)], -1)
    times = torch.full((n,), 2.0)
    frames = torch.rand(n, 1, 96, 96, generator=rng) * 1.9 - 1
    patch = (torch.rand(1, 1, 25, 30, generator=rng) * 1.8 - 0.9)
    place = PatchGrids(rect.numpy(), (25, 30))
    pose_np, time_np = poses.numpy().astype("float64"), times.numpy().astype("float64")

    def torch_one():
        with torch.no_grad():
            composite(frames[:1], *warp_patch(patch, patch_corners_pixels(rect, poses[:1], times[:1])))

    framed = frame_patch(patch)

    def grids_one():
        with torch.no_grad():
            grids, origins, _ = place(pose_np[:1], time_np[:1])
            composite_window(frames[:1], *sample_framed(framed, grids), origins)

    grids, origins, _ = place(pose_np, time_np)
    corners = patch_corners_pixels(rect, poses, times)
    leaf = patch.clone().requires_grad_(True)

    def full_pass2():
        composite(frames, *warp_patch(leaf, corners)).sum().backward()

    def window_pass2():
        composite_window(frames, *sample_framed(frame_patch(leaf), grids), origins).sum().backward()

    rows = [("one frame, no gradient (simulator pass)", torch_one, grids_one),
            ("28 frames, gradient to the patch (pass 2)", full_pass2, window_pass2)]
    print(f"placement: window {place.window} of 96x96")
    for name, ref, ours in rows:
        a = statistics.median(_timed(ref, repeats)) * 1e3
        b = statistics.median(_timed(ours, repeats)) * 1e3
        print(f"{name}: full-frame torch {a:7.3f} ms, attack path {b:7.3f} ms -> {a / b:5.1f}x")


def bench(batch: int, k: int, device: torch.device, repeats: int, warmup: int = 5) -> list[float]:
    rng = torch.Generator().manual_seed(0)
    stack = (torch.rand(batch, k, 96, 96, generator=rng) * 2 - 1).to(device)
    patch = (torch.rand(1, 1, 30, 25, generator=rng) * 1.8 - 0.9).to(device).requires_grad_(True)
    rect = torch.tensor(RECT, device=device)
    poses = torch.zeros(batch, k, 3, device=device)
    poses[..., 0] = 137.5 + torch.linspace(-3, 3, batch * k, device=device).reshape(batch, k)
    poses[..., 1] = 60.0 + torch.linspace(0, 10, batch * k, device=device).reshape(batch, k)
    poses[..., 2] = torch.linspace(-0.2, 0.2, batch * k, device=device).reshape(batch, k)
    poses.requires_grad_(True)
    times = torch.full((batch, k), 2.0, device=device)
    out_grad = torch.randn(batch, k, 96, 96, generator=rng).to(device)
    samples = []
    for i in range(warmup + repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        out = patch_frame_stack(stack, patch, rect, poses, times)
        out.backward(out_grad)
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i >= warmup:
            samples.append(time.perf_counter() - t0)
        patch.grad = None
        poses.grad = None
    return samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print("command:", shlex.join([sys.executable, *sys.argv]))
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, device {device}")
    for batch, k in [(1, 4), (25, 4)]:
        s = bench(batch, k, device, args.repeats)
        print(
            f"B={batch:2d} K={k}: forward+backward median {statistics.median(s) * 1e3:7.2f} ms, "
            f"best {min(s) * 1e3:7.2f} ms ({len(s)} repeats)"
        )
    if device.type == "cpu":
        bench_placement(args.repeats)


if __name__ == "__main__":
    main()
