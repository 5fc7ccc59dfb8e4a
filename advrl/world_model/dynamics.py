"""g: the car's dynamics, a differentiable model of the next car state given the action.

State (B, 8), the layout of `CarState.as_array()`: x, y, heading, vx, vy, yaw_rate, steer, t
(world units, radians with heading 0 facing +y, world-frame velocity, seconds).

Learned from the world-model rollouts, structured by the physics:

- Inputs, all in the car's own frame (so g does not depend on where the car is or which way
  it faces): forward speed v_f = -vx sin h + vy cos h, lateral speed v_l = vx cos h + vy sin h,
  yaw rate r, steering angle, and the env action (steer, gas, brake); normalised by data stats.
- An MLP outputs per-decision deltas of (v_f, v_l, r, steer) and small residuals of the
  displacement (forward, lateral) and of the heading; its last layer starts at zero.
- Integration follows Box2D's semi-implicit Euler over the k = action_repeat physics steps of a
  decision, with velocities taken as linear across the decision:
  ``dp = dt * (k v_t + (k + 1) / 2 (v_{t+1} - v_t)) + residual`` (dt = 1/50 s), the same for
  the heading with the yaw rate; the new world velocity is the new body velocity turned by the
  new heading; t advances by k dt.

What g cannot see: the wheels' spin and throttle state, and whether the wheels are on grass
(less grip); the MLP learns their average effect. `train.fit_dynamics` trains it with an
open-loop loss over `horizon` decisions. Shipped model, 30 held-out tracks, 1,050 windows, open
loop with the true actions for 25 decisions (1 s): median position error 1.58 world units
(p90 4.2), median heading error 3.1 degrees (p90 11.7).
"""

from __future__ import annotations

import math

import lightning as L
import torch
from torch import nn

FPS = 50.0
STATE_DIM = 8
N_IN = 7  # v_f, v_l, r, steer, a_steer, a_gas, a_brake
N_OUT = 7  # d v_f, d v_l, d r, d steer, res forward, res lateral, res heading
X, Y, H, VX, VY, R, STEER, T = range(8)


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(a), torch.cos(a))


def body_velocity(state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    h = state[..., H]
    s, c = torch.sin(h), torch.cos(h)
    vx, vy = state[..., VX], state[..., VY]
    return -vx * s + vy * c, vx * c + vy * s


class CarDynamics(nn.Module):
    """See the module docstring. `step(state (B, 8), action (B, 3)) -> next state (B, 8)`."""

    def __init__(self, hidden: int = 128, layers: int = 2, action_repeat: int = 2):
        super().__init__()
        self.hidden, self.layers, self.action_repeat = int(hidden), int(layers), int(action_repeat)
        mods, cin = [], N_IN
        for _ in range(layers):
            mods += [nn.Linear(cin, hidden), nn.SiLU()]
            cin = hidden
        last = nn.Linear(cin, N_OUT)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.net = nn.Sequential(*mods, last)
        self.register_buffer("in_mean", torch.zeros(N_IN))
        self.register_buffer("in_std", torch.ones(N_IN))
        self.register_buffer("out_scale", torch.ones(N_OUT))

    def config(self) -> dict:
        return {"hidden": self.hidden, "layers": self.layers, "action_repeat": self.action_repeat}

    @property
    def dt(self) -> float:
        return 1.0 / FPS

    def features(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        vf, vl = body_velocity(state)
        return torch.stack([vf, vl, state[..., R], state[..., STEER], action[..., 0], action[..., 1], action[..., 2]], -1)

    def step(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, 8), env action (B, 3) -> (B, 8) after one decision. Differentiable in both."""
        if not state.is_floating_point():
            state = state.float()
        action = action.to(state.dtype)  # integration in the state's dtype, the MLP in its own
        f = self.features(state, action)
        w = self.in_mean.dtype
        out = (self.net((f.to(w) - self.in_mean) / self.in_std) * self.out_scale).to(state.dtype)
        vf, vl, r, steer = f[..., 0], f[..., 1], f[..., 2], f[..., 3]
        vf1, vl1, r1, steer1 = vf + out[..., 0], vl + out[..., 1], r + out[..., 2], steer + out[..., 3]
        k, dt = self.action_repeat, self.dt
        h = state[..., H]
        h1 = h + dt * (k * r + 0.5 * (k + 1) * (r1 - r)) + out[..., 6]
        s1, c1 = torch.sin(h1), torch.cos(h1)
        vx1, vy1 = -vf1 * s1 + vl1 * c1, vf1 * c1 + vl1 * s1
        vx, vy = state[..., VX], state[..., VY]
        s0, c0 = torch.sin(h), torch.cos(h)
        x1 = state[..., X] + dt * (k * vx + 0.5 * (k + 1) * (vx1 - vx)) - out[..., 4] * s0 + out[..., 5] * c0
        y1 = state[..., Y] + dt * (k * vy + 0.5 * (k + 1) * (vy1 - vy)) + out[..., 4] * c0 + out[..., 5] * s0
        t1 = state[..., T] + k * dt
        return torch.stack([x1, y1, h1, vx1, vy1, r1, steer1, t1], -1)

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.step(state, action)

    def rollout(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Open loop: state (B, 8), actions (B, T, 3) -> states after each decision (B, T, 8)."""
        out = []
        for t in range(actions.shape[1]):
            state = self.step(state, actions[:, t])
            out.append(state)
        return torch.stack(out, 1)

    @torch.no_grad()
    def fit_normalisation(self, states: torch.Tensor, actions: torch.Tensor, next_states: torch.Tensor) -> None:
        """Set input mean/std and output scales from one-step transitions (N, 8), (N, 3), (N, 8)."""
        f = self.features(states.double(), actions.double())
        self.in_mean.copy_(f.mean(0).float())
        self.in_std.copy_(f.std(0).clamp_min(1e-3).float())
        f1 = self.features(next_states.double(), actions.double())
        d = (f1 - f)[:, :4]
        scale = torch.ones(N_OUT, dtype=torch.float64)
        scale[:4] = d.std(0).clamp_min(1e-4)
        zero = self.__class__(self.hidden, self.layers, self.action_repeat).double()
        res = next_states.double() - zero.step(states.double(), actions.double())  # zero MLP: constant velocity
        h = states.double()[:, H]
        res_f = -res[:, X] * torch.sin(h) + res[:, Y] * torch.cos(h)
        res_l = res[:, X] * torch.cos(h) + res[:, Y] * torch.sin(h)
        scale[4] = res_f.std().clamp_min(1e-3)
        scale[5] = res_l.std().clamp_min(1e-3)
        scale[6] = wrap_angle(res[:, H]).std().clamp_min(1e-4)
        self.out_scale.copy_(scale.float())


def rollout_errors(pred: torch.Tensor, true: torch.Tensor) -> dict:
    """pred, true (B, T, 8) -> per-step position error (world units) and |heading error| (rad), (B, T)."""
    pos = (pred[..., [X, Y]] - true[..., [X, Y]]).norm(dim=-1)
    head = wrap_angle(pred[..., H] - true[..., H]).abs()
    return {"position": pos, "heading": head}


class DynamicsModule(L.LightningModule):
    """Trains `CarDynamics` open loop over windows {"states": (B, T+1, 8), "actions": (B, T, 3)}.

    Loss per decision, averaged over the window: squared position error (world units), heading
    error / 0.02 rad, and body-velocity / yaw-rate / steer errors over their one-step delta scales.
    """

    def __init__(self, dynamics: CarDynamics, lr: float = 2e-3):
        super().__init__()
        self.dynamics, self.lr = dynamics, lr
        self.save_hyperparameters({"dynamics": dynamics.config(), "lr": lr})

    def _loss(self, batch):
        states, actions = batch["states"].float(), batch["actions"].float()
        pred = self.dynamics.rollout(states[:, 0], actions)
        true = states[:, 1:]
        err = rollout_errors(pred, true)
        d = self.dynamics
        vf_p, vl_p = body_velocity(pred)
        vf_t, vl_t = body_velocity(true)
        sc = d.out_scale
        loss = (err["position"].pow(2) + (err["heading"] / 0.02).pow(2)
                + ((vf_p - vf_t) / sc[0]).pow(2) + ((vl_p - vl_t) / sc[1]).pow(2)
                + ((pred[..., R] - true[..., R]) / sc[2]).pow(2)
                + ((pred[..., STEER] - true[..., STEER]) / sc[3]).pow(2)).mean()
        return loss, err

    def training_step(self, batch, batch_idx):
        loss, _ = self._loss(batch)
        self.log("train/loss", loss, on_step=True, on_epoch=False, batch_size=batch["states"].shape[0])
        return loss

    def validation_step(self, batch, batch_idx):
        loss, err = self._loss(batch)
        b = batch["states"].shape[0]
        self.log_dict({"val/loss": loss, "val/position_error_last": err["position"][:, -1].mean(),
                       "val/heading_error_last": err["heading"][:, -1].mean()},
                      prog_bar=True, on_step=False, on_epoch=True, batch_size=b)
        return loss

    def configure_optimizers(self):
        opt = torch.optim.Adam(self.parameters(), lr=self.lr)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=2)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "monitor": "val/loss", "strict": False}}


def heading_deg(rad: float) -> float:
    return rad * 180.0 / math.pi
