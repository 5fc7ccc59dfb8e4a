"""The MD-RNN of the world model: LSTM over (latent z_t, action a_t) -> mixture over z_{t+1}.

    input  [z_t (D), a_t (3, env action: steer, gas, brake)] -> LSTM(D + 3, hidden)
    head   Linear(hidden -> mixture parameters), K diagonal Gaussians over the next latent

Mixture weights: ``mixture="per_dim"`` (default) gives every latent dimension its own K
weights, i.e. the next latent is a product over dimensions of 1-D K-component mixtures (Ha and
Schmidhuber's original MDN-RNN); ``"shared"`` uses one set of K weights for all dimensions (a
K-component mixture of D-dimensional diagonal Gaussians, as the PyTorch port and the paper's
code do). Per-dimension weights avoid the shared-weight trouble noted for those ports: a
single component choice must fit all 32 dimensions at once.

Means: ``predict="delta"`` (default) parameterises component means as z_t + delta_k, so a
fresh network already predicts "no change" and the learned part is the motion.

Sigmas: log sigma = lo + (hi - lo) * sigmoid(raw), a soft bound in [log_sigma_min,
log_sigma_max] that keeps a sigma floor while never zeroing the gradient; `gmm_nll` also clamps
log sigma (hard) and works with log-softmax weights and log-sum-exp, so it stays finite for any
input.

Training (`MDRNNModule`): the teacher-forced mixture NLL per latent dimension over a window of
`seq_len` decisions, plus (``rollout_horizon`` H > 0, default 16) ``rollout_weight`` times the
latent MSE of the window's last H decisions imagined open loop from the real latent after a
teacher-forced prefix, feeding back the mixture means exactly as `WorldModel.imagine` does.
That term trades a little one-step NLL for better multi-step predictions, which the attack's
imagination mode feeds back for a whole window (`evaluate_world_model` reports both).

Deterministic prediction for the attack (`predict_mean`): ``"mean"`` (default) is the mixture
mean sum_k pi_k mu_k (per dimension for per_dim), smooth in the action; ``"top"`` takes the
most probable component's mean (per dimension for per_dim). Nothing is sampled.
"""

from __future__ import annotations

import math

import lightning as L
import torch
from torch import nn

from advrl.world_model.vae import image_grid, log_image

LOG_2PI = math.log(2.0 * math.pi)
NLL_LOG_SIGMA_MIN, NLL_LOG_SIGMA_MAX = -12.0, 12.0


def gmm_nll(target: torch.Tensor, logit_pi: torch.Tensor, mu: torch.Tensor, log_sigma: torch.Tensor,
            shared: bool = False) -> torch.Tensor:
    """Negative log-likelihood of `target` (..., D) under a diagonal Gaussian mixture.

    mu, log_sigma: (..., K, D). logit_pi: (..., K, D) for per-dimension weights, or (..., K) with
    ``shared=True``. Returns (...) nats, summed over the D dimensions. Stable: log-softmax,
    log-sum-exp, log sigma clamped to [-12, 12].
    """
    log_sigma = log_sigma.clamp(NLL_LOG_SIGMA_MIN, NLL_LOG_SIGMA_MAX)
    x = target.unsqueeze(-2)  # (..., 1, D)
    z = (x - mu) * torch.exp(-log_sigma)
    log_n = -0.5 * z.pow(2) - log_sigma - 0.5 * LOG_2PI  # (..., K, D)
    if shared:
        log_pi = torch.log_softmax(logit_pi, dim=-1)  # (..., K)
        return -torch.logsumexp(log_pi + log_n.sum(-1), dim=-1)
    log_pi = torch.log_softmax(logit_pi, dim=-2)  # (..., K, D)
    return -torch.logsumexp(log_pi + log_n, dim=-2).sum(-1)


class MDRNN(nn.Module):
    """See the module docstring. Hidden state: a tuple (h, c), each (B, hidden)."""

    def __init__(self, latent: int = 32, action: int = 3, hidden: int = 256, gaussians: int = 5,
                 mixture: str = "per_dim", predict: str = "delta", log_sigma_min: float = -6.0,
                 log_sigma_max: float = 2.0):
        super().__init__()
        if mixture not in ("per_dim", "shared"):
            raise ValueError(f"mixture={mixture!r}: allowed per_dim, shared")
        if predict not in ("delta", "absolute"):
            raise ValueError(f"predict={predict!r}: allowed delta, absolute")
        self.latent, self.action, self.hidden, self.gaussians = int(latent), int(action), int(hidden), int(gaussians)
        self.mixture, self.predict = mixture, predict
        self.log_sigma_min, self.log_sigma_max = float(log_sigma_min), float(log_sigma_max)
        self.lstm = nn.LSTM(latent + action, hidden, batch_first=True)
        K, D = self.gaussians, self.latent
        n_pi = K * D if mixture == "per_dim" else K
        self.head = nn.Linear(hidden, n_pi + 2 * K * D)
        with torch.no_grad():  # start near "no change", sigmas mid-range, uniform weights
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()
            if K > 1:  # spread the component means a little so they can specialise
                b = self.head.bias[n_pi:n_pi + K * D].view(K, D)
                b.copy_(torch.linspace(-0.1, 0.1, K).unsqueeze(1).expand(K, D))

    def config(self) -> dict:
        return {"latent": self.latent, "action": self.action, "hidden": self.hidden, "gaussians": self.gaussians,
                "mixture": self.mixture, "predict": self.predict, "log_sigma_min": self.log_sigma_min,
                "log_sigma_max": self.log_sigma_max}

    def initial_state(self, batch: int, device=None, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        device = device if device is not None else self.head.weight.device
        z = torch.zeros(batch, self.hidden, device=device, dtype=dtype)
        return z, z.clone()

    def _params(self, out: torch.Tensor, z: torch.Tensor) -> dict:
        K, D = self.gaussians, self.latent
        lead = out.shape[:-1]
        n_pi = K * D if self.mixture == "per_dim" else K
        logit_pi = out[..., :n_pi]
        logit_pi = logit_pi.reshape(*lead, K, D) if self.mixture == "per_dim" else logit_pi
        mu = out[..., n_pi:n_pi + K * D].reshape(*lead, K, D)
        if self.predict == "delta":
            mu = mu + z.unsqueeze(-2)
        raw = out[..., n_pi + K * D:].reshape(*lead, K, D)
        log_sigma = self.log_sigma_min + (self.log_sigma_max - self.log_sigma_min) * torch.sigmoid(raw)
        return {"logit_pi": logit_pi, "mu": mu, "log_sigma": log_sigma}

    def forward(self, z: torch.Tensor, action: torch.Tensor, hidden=None) -> dict:
        """z (B, T, D), action (B, T, 3) -> mixture params over z_{t+1} (B, T, ...) and "hidden"."""
        x = torch.cat([z, action.to(z.dtype)], dim=-1)
        h0 = None if hidden is None else (hidden[0].unsqueeze(0).contiguous(), hidden[1].unsqueeze(0).contiguous())
        out, (h, c) = self.lstm(x, h0)
        params = self._params(self.head(out), z)
        params["hidden"] = (h.squeeze(0), c.squeeze(0))
        return params

    def step(self, z: torch.Tensor, action: torch.Tensor, hidden=None) -> dict:
        """One decision: z (B, D), action (B, 3) -> params over z_{t+1} (B, ...) and "hidden"."""
        p = self.forward(z.unsqueeze(1), action.unsqueeze(1), hidden)
        return {k: (v if k == "hidden" else v.squeeze(1)) for k, v in p.items()}

    def nll(self, params: dict, target: torch.Tensor) -> torch.Tensor:
        """Nats per latent dimension, (...)."""
        return gmm_nll(target, params["logit_pi"], params["mu"], params["log_sigma"],
                       shared=self.mixture == "shared") / self.latent

    def predict_mean(self, params: dict, mode: str = "mean") -> torch.Tensor:
        """A deterministic next latent (..., D): the mixture mean ("mean") or top component ("top")."""
        mu = params["mu"]
        if self.mixture == "shared":
            pi = torch.softmax(params["logit_pi"], dim=-1).unsqueeze(-1)  # (..., K, 1)
        else:
            pi = torch.softmax(params["logit_pi"], dim=-2)  # (..., K, D)
        if mode == "mean":
            return (pi * mu).sum(-2)
        if mode == "top":
            idx = pi.expand_as(mu).argmax(-2, keepdim=True)
            return mu.gather(-2, idx).squeeze(-2)
        raise ValueError(f"mode={mode!r}: allowed mean, top")


class MDRNNModule(L.LightningModule):
    """Trains an `MDRNN` on windows {"mu", "logvar": (B, L+1, D), "actions": (B, L, 3)}.

    Validation logs the NLL, the latent MSE of the mixture mean against copying z_t, and (when
    a VAE is attached and the batch has frames) real next frames beside decoded predictions.
    """

    def __init__(self, mdrnn: MDRNN, lr: float = 1e-3, latent_input: str = "mean", vae=None, n_images: int = 8,
                 rollout_horizon: int = 0, rollout_weight: float = 0.0):
        super().__init__()
        self.mdrnn, self.lr, self.latent_input, self.n_images = mdrnn, lr, latent_input, n_images
        self.rollout_horizon, self.rollout_weight = int(rollout_horizon), float(rollout_weight)
        object.__setattr__(self, "_vae", vae)  # for images only; not a submodule, not checkpointed
        self.save_hyperparameters({"mdrnn": mdrnn.config(), "lr": lr, "latent_input": latent_input,
                                   "rollout_horizon": rollout_horizon, "rollout_weight": rollout_weight})

    def _latents(self, batch) -> torch.Tensor:
        mu = batch["mu"].float()
        if self.latent_input == "sample" and self.training:
            return mu + torch.randn_like(mu) * (0.5 * batch["logvar"].float()).exp()
        return mu

    def _step(self, batch):
        """Teacher-forced NLL over the window; with an open-loop horizon H, the window's last H
        decisions are also imagined open loop (mixture means fed back, as `WorldModel.imagine`
        does) from the real latent after a teacher-forced prefix, and their latent MSE is returned."""
        z = self._latents(batch)
        a = batch["actions"].float()
        L, H = a.shape[1], min(self.rollout_horizon, a.shape[1] - 1)
        if H <= 0:
            params = self.mdrnn(z[:, :-1], a)
            return self.mdrnn.nll(params, z[:, 1:]).mean(), None, params, z
        t0 = L - H
        p1 = self.mdrnn(z[:, :t0], a[:, :t0])
        p2 = self.mdrnn(z[:, t0:-1], a[:, t0:], p1["hidden"])
        params = {k: torch.cat([p1[k], p2[k]], 1) for k in ("logit_pi", "mu", "log_sigma")}
        nll = self.mdrnn.nll(params, z[:, 1:]).mean()
        zt, hidden, preds = z[:, t0], p1["hidden"], []
        for t in range(t0, L):
            p = self.mdrnn.step(zt, a[:, t], hidden)
            zt, hidden = self.mdrnn.predict_mean(p), p["hidden"]
            preds.append(zt)
        open_loop_mse = (torch.stack(preds, 1) - z[:, t0 + 1:]).pow(2).mean()
        return nll, open_loop_mse, params, z

    def _loss(self, nll, open_loop_mse):
        return nll if open_loop_mse is None else nll + self.rollout_weight * open_loop_mse

    def training_step(self, batch, batch_idx):
        nll, open_loop_mse, _, _ = self._step(batch)
        b = batch["mu"].shape[0]
        self.log("train/nll", nll, on_step=True, on_epoch=False, batch_size=b)
        if open_loop_mse is not None:
            self.log("train/rollout_mse", open_loop_mse, on_step=True, on_epoch=False, batch_size=b)
        return self._loss(nll, open_loop_mse)

    def validation_step(self, batch, batch_idx):
        nll, open_loop_mse, params, z = self._step(batch)
        if open_loop_mse is not None:
            self.log("val/rollout_mse", open_loop_mse, on_step=False, on_epoch=True, batch_size=z.shape[0])
        self.log("val/loss", self._loss(nll, open_loop_mse), on_step=False, on_epoch=True, batch_size=z.shape[0])
        pred = self.mdrnn.predict_mean(params)
        b = z.shape[0]
        self.log_dict({"val/nll": nll, "val/latent_mse": (pred - z[:, 1:]).pow(2).mean(),
                       "val/latent_mse_copy": (z[:, :-1] - z[:, 1:]).pow(2).mean()},
                      prog_bar=True, on_step=False, on_epoch=True, batch_size=b)
        vae = self._vae
        if batch_idx == 0 and vae is not None and "frames" in batch:
            n = min(self.n_images, z.shape[1] - 1)
            with torch.no_grad():
                t = torch.linspace(0, z.shape[1] - 2, n).long().to(z.device)
                real = vae.prepare(batch["frames"][0, t + 1]).squeeze(1)
                predicted = vae.decode(pred[0, t])
                recon = vae.decode(z[0, t + 1])
            log_image(self, "mdrnn/real_next_top_predicted_mid_vae_recon_bottom", image_grid([real, predicted, recon]))
        return nll

    def configure_optimizers(self):
        opt = torch.optim.Adam(self.parameters(), lr=self.lr)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=1)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "monitor": "val/loss", "strict": False}}
