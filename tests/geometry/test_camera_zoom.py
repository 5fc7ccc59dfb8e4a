"""The camera's one zoom: `camera_zoom` is the zoom gymnasium's renderer draws with, the fast
renderer's, and its module is light enough for a renderer to import."""

from __future__ import annotations

import os
import subprocess
import sys

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np  # noqa: E402
import torch  # noqa: E402

import advrl  # noqa: E402, F401
from advrl.envs.car_racing import CarRacingEnv  # noqa: E402
from advrl.envs.fast_renderer import View  # noqa: E402
from advrl.geometry.camera import FULL_ZOOM, camera_zoom  # noqa: E402


def test_camera_zoom_is_the_zoom_gymnasiums_renderer_and_the_fast_renderer_draw_with():
    env = CarRacingEnv(renderer="gymnasium")
    drawn = []
    base = env._render_road

    def record(zoom, translation, angle):  # gymnasium's _render passes the zoom it computed
        drawn.append((env.t, zoom))
        base(zoom, translation, angle)

    env._render_road = record
    try:
        env.reset(seed=3)
        for _ in range(60):  # 60 frames at 50 FPS: the zoom animation of the first second, then full zoom
            env.step(np.array([0.0, 0.3, 0.0], dtype=np.float32))
            assert View(env).zoom == camera_zoom(env.t)
    finally:
        env.close()
    ts = np.array([t for t, _ in drawn])
    assert (ts < 1.0).sum() >= 40 and (ts > 1.0).sum() >= 5
    for t, zoom in drawn:
        assert camera_zoom(t) == zoom  # the float path: the same number, bit for bit
    zooms = np.array([z for _, z in drawn])
    np.testing.assert_array_equal(camera_zoom(ts), zooms)  # NumPy
    np.testing.assert_array_equal(camera_zoom(torch.from_numpy(ts)).numpy(), zooms)  # torch, float64
    assert camera_zoom(None) == FULL_ZOOM == zooms[-1]


def test_the_renderers_import_the_camera_without_torch():
    code = ("import sys, advrl.envs.fast_renderer, advrl.envs.ground_patch, advrl.geometry.camera; "
            "print(sorted(m for m in ('torch', 'kornia', 'advrl.geometry.patch') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "SDL_VIDEODRIVER": "dummy"})
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
