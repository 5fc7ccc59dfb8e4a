"""Time one `patch_frame_stack` forward + backward (psi + warp + composite of a K-frame stack).

Run: .venv/bin/python benchmarks/bench_geometry.py [--threads 2] [--device cpu] [--repeats 50]

Prints the median and best wall time of one forward+backward (gradients wrt the patch and the
poses) for B=1, K=4 and B=25, K=4 (the paper's T=25 attack horizon), float32, 96x96 frames,
the paper's 25x30 patch.
"""

from __future__ import annotations

import argparse
import shlex
import statistics
import sys
import time

import torch

from advrl.geometry import patch_frame_stack


def bench(batch: int, k: int, device: torch.device, repeats: int, warmup: int = 5) -> list[float]:
    gen = torch.Generator().manual_seed(0)
    stack = (torch.rand(batch, k, 96, 96, generator=gen) * 2 - 1).to(device)
    patch = (torch.rand(1, 1, 30, 25, generator=gen) * 1.8 - 0.9).to(device).requires_grad_(True)
    rect = torch.tensor([[145.0, 90.0], [130.0, 90.0], [130.0, 72.0], [145.0, 72.0]], device=device)
    poses = torch.zeros(batch, k, 3, device=device)
    poses[..., 0] = 137.5 + torch.linspace(-3, 3, batch * k, device=device).reshape(batch, k)
    poses[..., 1] = 60.0 + torch.linspace(0, 10, batch * k, device=device).reshape(batch, k)
    poses[..., 2] = torch.linspace(-0.2, 0.2, batch * k, device=device).reshape(batch, k)
    poses.requires_grad_(True)
    times = torch.full((batch, k), 2.0, device=device)
    out_grad = torch.randn(batch, k, 96, 96, generator=gen).to(device)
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


if __name__ == "__main__":
    main()
