"""f-hat: the one interface the attack uses to predict frames (and car states) from actions.

``WorldModel(vae, mdrnn, dynamics)`` wraps the three trained parts:

    z_t      = vae.encode(frame_t).mu                     (deterministic posterior mean)
    params   = mdrnn.step(z_t, a_t, hidden)               (LSTM state carries the history)
    z_{t+1}  = mixture mean (or top component) of params  (`mode`, no sampling)
    frame    = vae.decode(z_{t+1})                        (B, res, res) normalised gray
    s_{t+1}  = dynamics.step(s_t, a_t)                    (g; None when no state is given)

All of it is differentiable in the action (and in the input frame), batched over B, and runs on
whatever device the modules are on (inputs are moved there). Frames may be given as
(B, H, W) or as stacks (B, C, H, W), of which the newest frame (channel -1) is used, in
normalised gray float or uint8 luma; they are area-resized to the VAE's resolution.
Predicted frames come at the VAE's resolution: compare a target with `to_model(target)`.

Teacher forcing (the paper's closed loop): call `step` with the real frame at each decision and
keep only `next_hidden` (`teacher_forced_latents` and `teacher_forced_frames` do it for a whole
window). Pure imagination: `imagine` feeds its own predicted latents back.

A model trained at action repeat k serves an env at repeat n * k (`with_repeat(n)`): one env
decision is n of the model's decisions with the same action, the latent fed back in between and
g composed n times (`RepeatedDynamics`).

A model may come without an MD-RNN (``mdrnn=None``: g and the VAE only, e.g. a g trained at an
action repeat no MD-RNN was trained at): it predicts car states, and every frame prediction
(`step_latent`, `teacher_forced_frames`, `imagine`) raises a `ValueError` saying so.
"""

from __future__ import annotations

import torch
from torch import nn

from advrl.world_model.dynamics import CarDynamics
from advrl.world_model.mdrnn import MDRNN
from advrl.world_model.vae import VAE, to_resolution

Hidden = tuple[torch.Tensor, torch.Tensor]


class RepeatedDynamics(nn.Module):
    """g composed ``n`` times with the same action: one decision at ``n`` times g's action repeat."""

    def __init__(self, base: CarDynamics, n: int):
        super().__init__()
        self.base, self.n = base, int(n)
        self.action_repeat = base.action_repeat * self.n

    def step(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        for _ in range(self.n):
            state = self.base.step(state, action)
        return state

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.step(state, action)

    rollout = CarDynamics.rollout  # open loop over this class's step


class WorldModel(nn.Module):
    def __init__(self, vae: VAE, mdrnn: MDRNN | None, dynamics: CarDynamics | None = None, mode: str = "mean",
                 repeat: int = 1):
        super().__init__()
        if mdrnn is not None and vae.latent != mdrnn.latent:
            raise ValueError(f"VAE latent {vae.latent} != MD-RNN latent {mdrnn.latent}")
        if mode not in ("mean", "top"):
            raise ValueError(f"mode={mode!r}: allowed mean, top")
        if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
            raise ValueError(f"repeat={repeat!r} must be an int >= 1")
        if repeat > 1 and dynamics is not None and not isinstance(dynamics, RepeatedDynamics):
            dynamics = RepeatedDynamics(dynamics, repeat)
        self.vae, self.mdrnn, self.dynamics, self.mode, self.repeat = vae, mdrnn, dynamics, mode, repeat

    def with_repeat(self, n: int) -> WorldModel:
        """The same networks serving an env whose decision is ``n`` of this model's decisions."""
        base = self.dynamics.base if isinstance(self.dynamics, RepeatedDynamics) else self.dynamics
        out = WorldModel(self.vae, self.mdrnn, base, self.mode, n)
        out.train(self.training)
        return out

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    @property
    def resolution(self) -> int:
        return self.vae.resolution

    @property
    def latent(self) -> int:
        return self.vae.latent

    def _need_mdrnn(self) -> MDRNN:
        if self.mdrnn is None:
            raise ValueError("this world model has no MD-RNN (its checkpoint holds g and the VAE only): it "
                             "predicts car states, not frames")
        return self.mdrnn

    def initial_state(self, batch: int) -> Hidden:
        """A zero LSTM state for `batch` rollouts."""
        return self._need_mdrnn().initial_state(batch, device=self.device)

    def to_model(self, frames: torch.Tensor) -> torch.Tensor:
        """Frames or targets -> (B, res, res) at the model's resolution (what predictions are compared with)."""
        return to_resolution(frames.to(self.device), self.resolution).squeeze(1)

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Frames -> posterior means (B, latent)."""
        return self.vae.encode(frames.to(self.device))[0]

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """(..., latent) -> (..., res, res)."""
        lead = z.shape[:-1]
        out = self.vae.decode(z.reshape(-1, z.shape[-1]))
        return out.reshape(*lead, *out.shape[-2:])

    def _latent(self, frame_or_latent: torch.Tensor) -> torch.Tensor:
        x = frame_or_latent.to(self.device)
        if x.dim() == 2 and x.shape[-1] == self.latent:
            return x
        return self.encode(x)

    def step_latent(self, z: torch.Tensor, hidden: Hidden | None, action: torch.Tensor) -> tuple[torch.Tensor, Hidden]:
        """z_t (B, D), a_t (B, 3) -> (z_{t+1} (B, D), next hidden); no decoding."""
        self._need_mdrnn()
        if hidden is None:
            hidden = self.initial_state(z.shape[0])
        action = action.to(self.device, z.dtype)
        for _ in range(self.repeat):  # the model's own latent fed back between its decisions
            p = self.mdrnn.step(z, action, hidden)
            z, hidden = self.mdrnn.predict_mean(p, self.mode), p["hidden"]
        return z, hidden

    def teacher_forced_latents(self, z: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The next latent after each decision of a real window: z (T, D) the real frames' latents,
        actions (T, 3) -> (T, D), the LSTM state carried along the window from zeros. At
        ``repeat == 1`` one sequence call; otherwise each decision's sub-steps in turn."""
        actions = actions.to(self.device, z.dtype)
        if self.repeat == 1:
            self._need_mdrnn()
            return self.mdrnn.predict_mean(self.mdrnn(z[None], actions[None], None), self.mode)[0]
        hidden, out = None, []
        for t in range(z.shape[0]):
            nxt, hidden = self.step_latent(z[t:t + 1], hidden, actions[t:t + 1])
            out.append(nxt)
        return torch.cat(out)

    def teacher_forced_frames(self, frames: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """f-hat teacher-forced on a real window (the closed loop's prediction): frames (T, H, W) the
        real frame at each decision, actions (T, 3) -> the predicted next frames (T, res, res).

        The real frames are encoded without a gradient (they are the simulator's constants), the
        LSTM runs over the T (latent, action) pairs (`teacher_forced_latents`), and the predicted
        latents decode as one batch: differentiable in the actions.
        """
        with torch.no_grad():
            z = self.encode(frames)  # (T, D)
        return self.decode(self.teacher_forced_latents(z, actions))

    def step(self, frame_or_latent: torch.Tensor, hidden: Hidden | None, action: torch.Tensor,
             car_state: torch.Tensor | None = None):
        """One decision.

        frame_or_latent: the current frame(s) (B, H, W) / (B, C, H, W), or a latent (B, latent).
        hidden: the LSTM state (`initial_state`, or the previous call's), or None (zeros).
        action: env actions (B, 3). car_state: (B, 8) in `CarState` layout, or None.
        Returns (pred_next_frame (B, res, res), pred_next_latent (B, latent), next_hidden,
        next_car_state (B, 8) or None).
        """
        z = self._latent(frame_or_latent)
        z1, h1 = self.step_latent(z, hidden, action)
        s1 = None
        if car_state is not None:
            if self.dynamics is None:
                raise ValueError("car_state given but this WorldModel has no dynamics model")
            s1 = self.dynamics.step(car_state.to(self.device), action.to(self.device))
        return self.vae.decode(z1), z1, h1, s1

    def imagine(self, start_frame: torch.Tensor, start_state: torch.Tensor | None, actions: torch.Tensor,
                hidden: Hidden | None = None):
        """Open loop from one real frame: feed the model's own latents back for T decisions.

        start_frame: (B, H, W) / (B, C, H, W) frames or (B, latent); start_state (B, 8) or None;
        actions (B, T, 3). Returns (frames (B, T, res, res), states (B, T, 8) or None), frame t
        being the prediction after action t.
        """
        z = self._latent(start_frame)
        actions = actions.to(self.device, z.dtype)
        zs = []
        for t in range(actions.shape[1]):
            z, hidden = self.step_latent(z, hidden, actions[:, t])
            zs.append(z)
        frames = self.decode(torch.stack(zs, 1))
        states = None
        if start_state is not None:
            if self.dynamics is None:
                raise ValueError("start_state given but this WorldModel has no dynamics model")
            states = self.dynamics.rollout(start_state.to(self.device), actions)
        return frames, states
