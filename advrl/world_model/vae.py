"""The VAE of the world model (the paper's f-hat encoder/decoder), on one grayscale frame.

Resolution: the stored 96x96 agent frame (normalised gray, dashboard kept) is area-averaged to
`resolution` x `resolution` (default 64) with half the World Models widths (16-32-64-128), so
that it trains on two CPU cores and decodes a window of frames, forward and backward, within
each attack iteration; the road, the grass squares' edges and the car stay visible at that
resolution (`evaluate_world_model` reports the held-out reconstruction error). Everything the attack compares
happens at that resolution: `to_resolution` maps a target (or any frame) the same way,
differentiably.

    encoder: 4 x [conv k4 s2 p1 + ReLU] (channels c0..c3), res -> res/16; fc -> mu, logvar
    decoder: fc -> c3 x res/16 x res/16, 4 x [transposed conv k4 s2 p1] (ReLU between),
             sigmoid scaled to the gray range [GRAY_LO, GRAY_HI]

`decode` returns (B, res, res) frames in the same normalised gray as the agent's observations.

Loss (`VAEModule`): per-sample summed squared error over pixels + beta * KL, where the KL term is
``sum_d max(mean_batch KL_d, kl_free_bits)`` (free bits, World Models' KL tolerance): a dimension
whose KL is below the floor gets no push towards the prior, which prevents the posterior
collapse seen in World-Models ports. Optionally beta ramps up linearly over `beta_warmup_steps`.
"""

from __future__ import annotations

from collections.abc import Sequence

import lightning as L
import torch
import torch.nn.functional as F
from torch import nn

from advrl.geometry.gray import GRAY_HI, GRAY_LO

LOGVAR_MIN, LOGVAR_MAX = -12.0, 6.0


def as_gray(frames: torch.Tensor) -> torch.Tensor:
    """uint8 luma (stored frames) -> normalised gray float; float input passes unchanged."""
    if frames.dtype == torch.uint8:
        return frames.float() / 128.0 - 1.0
    return frames


def to_resolution(frames: torch.Tensor, resolution: int) -> torch.Tensor:
    """Frames (B, H, W), (B, C, H, W) (the newest frame, channel -1, is used) or uint8
    -> (B, 1, res, res) normalised gray, by area averaging (differentiable)."""
    x = as_gray(frames)
    if x.dim() == 3:
        x = x.unsqueeze(1)
    elif x.dim() == 4:
        x = x[:, -1:]
    else:
        raise ValueError(f"frames must be (B, H, W) or (B, C, H, W), got {tuple(frames.shape)}")
    if x.shape[-2:] != (resolution, resolution):
        x = F.interpolate(x, size=(resolution, resolution), mode="area")
    return x


class VAE(nn.Module):
    """Convolutional VAE, 1 x res x res gray frames <-> `latent`-dim codes (see module docstring)."""

    def __init__(self, latent: int = 32, resolution: int = 64, channels: Sequence[int] = (16, 32, 64, 128)):
        super().__init__()
        if resolution % 16:
            raise ValueError(f"resolution={resolution} must be a multiple of 16")
        if len(channels) != 4:
            raise ValueError(f"channels={channels!r} must have 4 entries")
        self.latent, self.resolution, self.channels = int(latent), int(resolution), tuple(int(c) for c in channels)
        c = self.channels
        self.s0 = resolution // 16
        layers, cin = [], 1
        for co in c:
            layers += [nn.Conv2d(cin, co, 4, 2, 1), nn.ReLU()]
            cin = co
        self.encoder = nn.Sequential(*layers, nn.Flatten())
        flat = c[3] * self.s0 * self.s0
        self.fc_mu = nn.Linear(flat, latent)
        self.fc_logvar = nn.Linear(flat, latent)
        self.fc_dec = nn.Linear(latent, flat)
        dec = []
        for ci, co in zip((c[3], c[2], c[1]), (c[2], c[1], c[0]), strict=True):
            dec += [nn.ConvTranspose2d(ci, co, 4, 2, 1), nn.ReLU()]
        dec += [nn.ConvTranspose2d(c[0], 1, 4, 2, 1)]
        self.decoder = nn.Sequential(*dec)

    def config(self) -> dict:
        return {"latent": self.latent, "resolution": self.resolution, "channels": list(self.channels)}

    def prepare(self, frames: torch.Tensor) -> torch.Tensor:
        """Any frames (see `to_resolution`) -> (B, 1, res, res) input."""
        return to_resolution(frames, self.resolution)

    def encode(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """frames -> (mu, logvar), each (B, latent)."""
        h = self.encoder(self.prepare(frames))
        return self.fc_mu(h), self.fc_logvar(h).clamp(LOGVAR_MIN, LOGVAR_MAX)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """(B, latent) -> (B, res, res) frames in normalised gray."""
        h = F.relu(self.fc_dec(z)).view(-1, self.channels[3], self.s0, self.s0)
        return GRAY_LO + (GRAY_HI - GRAY_LO) * torch.sigmoid(self.decoder(h)).squeeze(1)

    def forward(self, frames: torch.Tensor, sample: bool = True):
        """frames -> (reconstruction (B, res, res), mu, logvar)."""
        mu, logvar = self.encode(frames)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp() if sample else mu
        return self.decode(z), mu, logvar


def kl_per_dim(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(q(z|x) || N(0, I)) per sample and dimension, (B, D)."""
    return 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar)


def vae_loss(recon: torch.Tensor, target: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor,
             beta: float = 1.0, free_bits: float = 0.5) -> dict:
    """recon, target (B, res, res); returns loss and its parts (per-sample sums, batch means)."""
    se = (recon - target).pow(2).flatten(1).sum(1).mean()
    kl_d = kl_per_dim(mu, logvar).mean(0)  # (D,), batch mean
    kl_term = torch.clamp(kl_d, min=free_bits).sum()
    return {"loss": se + beta * kl_term, "recon": se, "kl": kl_d.sum(), "kl_term": kl_term,
            "mse": (recon - target).pow(2).mean(), "active_dims": (kl_d > 0.5 * max(free_bits, 0.02)).sum()}


def image_grid(rows: Sequence[torch.Tensor], pad: int = 1) -> torch.Tensor:
    """rows: tensors (N, H, W) in normalised gray -> one (1, H', W') image in [0, 1] for TensorBoard.

    Each row tensor becomes one row of N tiles (e.g. originals, then reconstructions)."""
    out = []
    for r in rows:
        r = ((r.detach().float().cpu() - GRAY_LO) / (GRAY_HI - GRAY_LO)).clamp(0, 1)
        r = F.pad(r, (pad, pad, pad, pad), value=1.0)
        out.append(torch.cat(list(r), dim=1))
    return torch.cat(out, dim=0).unsqueeze(0)


def log_image(module: L.LightningModule, tag: str, img: torch.Tensor) -> None:
    logger = module.logger
    exp = getattr(logger, "experiment", None) if logger is not None else None
    if exp is not None and hasattr(exp, "add_image"):
        exp.add_image(tag, img, module.global_step)


class VAEModule(L.LightningModule):
    """Trains a `VAE` on batches {"frame": uint8 (B, S, S)}; logs originals beside reconstructions."""

    def __init__(self, vae: VAE, lr: float = 1e-3, beta: float = 1.0, kl_free_bits: float = 0.5,
                 beta_warmup_steps: int = 0, n_images: int = 8):
        super().__init__()
        self.vae = vae
        self.lr, self.beta, self.free_bits = lr, beta, kl_free_bits
        self.beta_warmup_steps, self.n_images = beta_warmup_steps, n_images
        self.save_hyperparameters({"vae": vae.config(), "lr": lr, "beta": beta, "kl_free_bits": kl_free_bits,
                                   "beta_warmup_steps": beta_warmup_steps})

    def _beta(self) -> float:
        if self.beta_warmup_steps <= 0:
            return self.beta
        return self.beta * min(1.0, self.global_step / self.beta_warmup_steps)

    def _step(self, batch, beta: float):
        target = self.vae.prepare(batch["frame"]).squeeze(1)
        recon, mu, logvar = self.vae(batch["frame"], sample=self.training)
        return vae_loss(recon, target, mu, logvar, beta, self.free_bits), target, recon

    def training_step(self, batch, batch_idx):
        out, _, _ = self._step(batch, self._beta())
        self.log_dict({f"train/{k}": v.float() for k, v in out.items()}, prog_bar=False, on_step=True,
                      on_epoch=False, batch_size=batch["frame"].shape[0])
        self.log("train/beta", self._beta(), on_step=True, on_epoch=False)
        return out["loss"]

    def validation_step(self, batch, batch_idx):
        out, target, recon = self._step(batch, self.beta)
        self.log_dict({f"val/{k}": v.float() for k, v in out.items()}, prog_bar=True, on_step=False,
                      on_epoch=True, batch_size=batch["frame"].shape[0])
        if batch_idx == 0:
            idx = torch.linspace(0, target.shape[0] - 1, min(self.n_images, target.shape[0])).long()
            log_image(self, "vae/original_top_recon_bottom", image_grid([target[idx], recon[idx]]))
        return out["loss"]

    def configure_optimizers(self):
        opt = torch.optim.Adam(self.parameters(), lr=self.lr)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=1)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "monitor": "val/loss", "strict": False}}
