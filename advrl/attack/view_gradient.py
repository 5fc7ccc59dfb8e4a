"""The exact closed-loop gradient (attack.view_gradient): how the whole view moves with the car,
in Alg. 1's backward pass.

In pass 2 of the closed loop (`advrl.attack.closed_loop`) a frame's background is the simulator's,
a constant: with ``pose_gradient`` the gradient knows how the patch's place in the frame moves with
the car (through g) but not how the road, the grass, the car's front wheels and the dashboard's
bars move with it: not the policy's own recovery when it sees the road slip away. With
attack.view_gradient each frame a stack shows after decision 0 is

    frame_t = sim_frame_t + (R(s_t) - R(s_t).detach()),   the patch then pasted on it at s_t's pose

where R is the differentiable renderer of the agent's view without the patch
(`advrl.envs.view_renderer.ViewRenderer`) on attack.view's ground map, as the unrolled model
reads it (by default the track's polygons rasterised: the closed loop has the simulator, so its
map is the track's own; built by the unrolled model's builder,
`advrl.attack.unrolled.build_unrolled`, once per attack), and s_t the car states along g's chain
(the simulator's values, g's gradient) of the actions before t, each of which sees the frames
before it: a_t moves every later state, frame and action (`closed_loop._recurrent_actions`, the
policy's T calls one after another). The added term is zero in value, so the frames, the actions
and the loss stay the simulator's exactly; its gradient is R's derivative in the state (pose,
velocity, yaw rate, steering). The patch is pasted over this background, so where it covers a
pixel it blocks the background's gradient there, and its own gradient stays the composite's.

A state whose view R does not draw (in the zoom animation, or reading ground beyond the map: an
attacked car far from the window's paths) adds no view term: its frame's gradient is the patch's
alone.
"""

from __future__ import annotations

import torch

from advrl.config.schema import ConfigError, ViewConfig
from advrl.envs.ground_map import FULL_ZOOM_MIN_T, MapCoverageError
from advrl.envs.view_renderer import ViewRenderer


class ViewGradient:
    """The background's motion term of attack.view_gradient on one renderer (module docstring)."""

    def __init__(self, renderer: ViewRenderer):
        self.renderer = renderer

    @classmethod
    def build(cls, p, view: ViewConfig, seed: int = 0) -> ViewGradient:
        """R for the nominal problem ``p`` (`advrl.attack.optimise.AttackProblem`): the unrolled
        model's renderer on attack.view's map (``view``: its map, texels_per_unit and rollouts;
        ``seed``: the learned map's recorded drives') around the window's paths and Phi (it spans
        the view's reach and a margin beyond them, so the K conditions' windows of attack.eot lie
        on it too)."""
        from advrl.attack.unrolled import build_unrolled  # it builds on the attack's problem: imported here

        try:
            return cls(build_unrolled(p, view, seed).renderer)
        except (ConfigError, MapCoverageError) as e:
            raise ConfigError(f"attack.view_gradient=true: {str(e).removeprefix('attack.mode=imagination: ')}") from None

    def drawn(self, states: torch.Tensor) -> torch.Tensor:
        """(N, 8) car states -> (N,) bool: the states whose view R draws (full zoom, on the map)."""
        with torch.no_grad():
            s = states.detach()
            ok = (s[:, 7] >= FULL_ZOOM_MIN_T - 1e-6) & torch.isfinite(s).all(1)
            for i in torch.nonzero(ok).flatten().tolist():
                try:
                    self.renderer.check_coverage(s[i:i + 1])
                except MapCoverageError:
                    ok[i] = False
        return ok

    def motion(self, states: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(N, 8) car states carrying a gradient -> (N, 96, 96) in ``dtype``: ``R(s) - R(s).detach()``
        (zero in value, R's gradient in the states), zero for the states R does not draw (`drawn`)."""
        ok = self.drawn(states)
        idx = torch.nonzero(ok).flatten().to(states.device)
        out = states.new_zeros(states.shape[0], 96, 96, dtype=dtype)
        if not idx.numel():
            return out
        r = self.renderer
        view = r.frames(states[idx].to(r.device), check=False).to(device=states.device, dtype=dtype)
        moved = view - view.detach()
        return moved if idx.numel() == states.shape[0] else out.index_copy(0, idx, moved)
