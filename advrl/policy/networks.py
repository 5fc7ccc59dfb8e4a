"""The paper's Beta actor-critic CNN (the layout of its released PPO agent).

Observation: (B, 4, 96, 96) float32, the last 4 agent frames in the paper's normalised gray
(``rgb . [0.299, 0.587, 0.114] / 128 - 1``), as `advrl.envs.wrappers.make_agent_env` gives them.

    cnn_base: conv 4->8 k4 s2, 8->16 k3 s2, 16->32 k3 s2, 32->64 k3 s2, 64->128 k3 s1,
              128->256 k3 s1, ReLU after each                          -> (B, 256)
    v:        256 -> 100 -> ReLU -> 1                                  value
    fc:       256 -> 100 -> ReLU                                       actor trunk
    alpha_head / beta_head: 100 -> 3 -> Softplus() + 1                 Beta(alpha, beta) > 1

The Beta distribution lives in [0, 1]^3 ("Beta space"); env actions are
``a * [2, 1, 1] + [-1, 0, 0]`` = (steer in [-1, 1], gas in [0, 1], brake in [0, 1]).
Parameter names match the PPO state dict (``cnn_base.0.weight`` ... ``beta_head.0.bias``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.distributions import Beta

ACTION_DIM = 3
OBS_SHAPE = (4, 96, 96)
# Beta space [0, 1]^3 -> env actions: a * SCALE + OFFSET.
ACTION_SCALE = (2.0, 1.0, 1.0)
ACTION_OFFSET = (-1.0, 0.0, 0.0)


def to_env_action(a01: torch.Tensor) -> torch.Tensor:
    """Beta-space action (..., 3) in [0, 1] -> env action (steer, gas, brake). Differentiable."""
    scale = a01.new_tensor(ACTION_SCALE)
    offset = a01.new_tensor(ACTION_OFFSET)
    return a01 * scale + offset


def from_env_action(action: torch.Tensor) -> torch.Tensor:
    """Env action (..., 3) -> Beta space [0, 1]^3 (inverse of `to_env_action`, not clamped)."""
    scale = action.new_tensor(ACTION_SCALE)
    offset = action.new_tensor(ACTION_OFFSET)
    return (action - offset) / scale


class BetaActorCritic(nn.Module):
    """CNN actor-critic with a Beta policy over 3 actions; see the module docstring."""

    arch = "paper_beta_cnn"

    def __init__(self, in_frames: int = 4):
        super().__init__()
        self.cnn_base = nn.Sequential(
            nn.Conv2d(in_frames, 8, kernel_size=4, stride=2),  # -> 8 x 47 x 47
            nn.ReLU(),
            nn.Conv2d(8, 16, kernel_size=3, stride=2),  # -> 16 x 23 x 23
            nn.ReLU(),
            nn.Conv2d(16, 32, kernel_size=3, stride=2),  # -> 32 x 11 x 11
            nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=3, stride=2),  # -> 64 x 5 x 5
            nn.ReLU(),
            nn.Conv2d(64, 128, kernel_size=3, stride=1),  # -> 128 x 3 x 3
            nn.ReLU(),
            nn.Conv2d(128, 256, kernel_size=3, stride=1),  # -> 256 x 1 x 1
            nn.ReLU(),
        )
        self.v = nn.Sequential(nn.Linear(256, 100), nn.ReLU(), nn.Linear(100, 1))
        self.fc = nn.Sequential(nn.Linear(256, 100), nn.ReLU())
        self.alpha_head = nn.Sequential(nn.Linear(100, ACTION_DIM), nn.Softplus())
        self.beta_head = nn.Sequential(nn.Linear(100, ACTION_DIM), nn.Softplus())
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        # The PPO project's init: Xavier-uniform convs (gain for ReLU), small constant bias.
        if isinstance(m, nn.Conv2d):
            nn.init.xavier_uniform_(m.weight, gain=nn.init.calculate_gain("relu"))
            nn.init.constant_(m.bias, 0.1)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def features(self, obs: torch.Tensor, channels_last: int = 0) -> torch.Tensor:
        """(B, 4, 96, 96) -> (B, 256). ``channels_last=n``: the first n convolutions on
        channels-last tensors (and the ReLUs between them), the rest as usual. The backend may sum
        a layer in another order in that layout (another float rounding): `channels_last_layers`
        finds the layers where it gives the same numbers."""
        if obs.dim() != 4 or tuple(obs.shape[-2:]) != OBS_SHAPE[-2:]:
            raise ValueError(f"obs must be (B, frames, 96, 96), got {tuple(obs.shape)}")
        if not channels_last:
            return self.cnn_base(obs).flatten(1)
        x = obs.contiguous(memory_format=torch.channels_last)
        for i, module in enumerate(self.cnn_base):
            if i == 2 * int(channels_last) - 1:  # conv, ReLU, conv, ReLU, ...: before the n-th ReLU
                x = x.contiguous()
            x = module(x)
        return x.contiguous().flatten(1)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, 4, 96, 96) -> alpha (B, 3), beta (B, 3), value (B,)."""
        x = self.features(obs)
        value = self.v(x).squeeze(-1)
        h = self.fc(x)
        alpha = self.alpha_head(h) + 1.0
        beta = self.beta_head(h) + 1.0
        return alpha, beta, value

    def act(self, obs: torch.Tensor, deterministic: bool = True, channels_last: int = 0) -> torch.Tensor:
        """Env actions (B, 3). Deterministic = Beta mean alpha / (alpha + beta), differentiable.

        The stochastic branch samples with `rsample` (reparameterised), so it is differentiable too.
        ``channels_last``: see `features`.
        """
        h = self.fc(self.features(obs, channels_last))  # the value head is not needed for the action
        alpha = self.alpha_head(h) + 1.0
        beta = self.beta_head(h) + 1.0
        if deterministic:
            a01 = alpha / (alpha + beta)
        else:
            a01 = Beta(alpha, beta).rsample()
        return to_env_action(a01)

    def frozen_actor(self):
        """`act` (deterministic) as a plain function of the observation for frozen weights: the
        same ops on the same weights, so the same numbers, without the modules' per-call overhead.
        Differentiable in the observation (the unrolled model's policy calls), not in the weights
        (they are read once); the attack's simulator pass calls it under `torch.no_grad` once per
        decision at batch 1."""
        convs = [(m.weight, m.bias, m.stride) for m in self.cnn_base if isinstance(m, nn.Conv2d)]
        fc, alpha_head, beta_head = self.fc[0], self.alpha_head[0], self.beta_head[0]
        scale, offset = {}, {}

        def act(obs: torch.Tensor) -> torch.Tensor:
            if obs.dim() != 4 or tuple(obs.shape[-2:]) != OBS_SHAPE[-2:]:
                raise ValueError(f"obs must be (B, frames, 96, 96), got {tuple(obs.shape)}")
            x = obs
            for w, b, stride in convs:
                x = F.relu(F.conv2d(x, w, b, stride), inplace=True)
            h = F.relu(F.linear(x.flatten(1), fc.weight, fc.bias), inplace=True)
            alpha = F.softplus(F.linear(h, alpha_head.weight, alpha_head.bias)) + 1.0
            beta = F.softplus(F.linear(h, beta_head.weight, beta_head.bias)) + 1.0
            a01 = alpha / (alpha + beta)
            key = (a01.dtype, a01.device)
            if key not in scale:
                scale[key], offset[key] = a01.new_tensor(ACTION_SCALE), a01.new_tensor(ACTION_OFFSET)
            return a01 * scale[key] + offset[key]  # `to_env_action`

        return act

    def channels_last_layers(self, batch: int, trials: int = 2, seed: int = 0) -> int:
        """The most leading convolutions (0 .. 3) that give `act` the same numbers, forward and input
        gradient, bit for bit, on channels-last tensors as contiguous ones, at this batch size,
        device and thread count (checked on `trials` random observations): the layers where the
        backend computes the same sums in the same order in both layouts, where channels-last is
        faster (the batched pass of the attack)."""
        gen = torch.Generator().manual_seed(seed)
        obs = [(torch.rand(batch, *OBS_SHAPE, generator=gen) * 3 - 1).to(self.device) for _ in range(trials)]
        grads = [torch.randn(batch, ACTION_DIM, generator=gen).to(self.device) for _ in range(trials)]

        def run(x, w, n):
            x = x.clone().requires_grad_(True)
            a = self.act(x, channels_last=n)
            (g,) = torch.autograd.grad(a, x, w)
            return a.detach(), g

        with torch.enable_grad():
            plain = [run(x, w, 0) for x, w in zip(obs, grads, strict=True)]
            for n in (3, 2, 1):
                if all(torch.equal(a, a0) and torch.equal(g, g0)
                       for (a, g), (a0, g0) in ((run(x, w, n), ref) for x, w, ref in zip(obs, grads, plain,
                                                                                           strict=True))):
                    return n
        return 0

    @torch.no_grad()
    def act_np(self, obs, deterministic: bool = True):
        """Convenience for rollouts: numpy obs (4, 96, 96) or (B, 4, 96, 96) -> numpy env action(s)."""
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        single = x.dim() == 3
        if single:
            x = x.unsqueeze(0)
        a = self.act(x, deterministic=deterministic).cpu().numpy()
        return a[0] if single else a
