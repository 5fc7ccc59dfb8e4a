"""Config dataclasses of the attacker's world model (`world_model.*`, `conf/world_model/default.yaml`).

Every dataclass checks its ranges in ``__post_init__``; a bad value raises one `ConfigError`
(a `ValueError`) line ``world_model.<key>=<value> ...: allowed ...``. The types are plain
(int, float, str, bool, list[int]) so that Hydra can store them as structured configs.
`WorldModelConfig.from_dict` builds the whole tree from a plain dict (e.g. a YAML file or
``OmegaConf.to_container(cfg.world_model)``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field
from typing import Any

from advrl.config.checks import ConfigError, check_choice, check_float, check_int

POLICIES = ("paper_ppo", "a2c", "random", "straight", "weave")
RENDERERS = ("auto", "fast", "gymnasium")
MIXTURES = ("per_dim", "shared")
PREDICT = ("delta", "absolute")
LATENT_INPUTS = ("mean", "sample")
ACCELERATORS = ("cpu", "auto", "gpu", "cuda")

K = "world_model"


def _check_stage(stage: str, cfg, batch_size_max: int = 4096) -> None:
    """The keys every training stage has (`world_model.<stage>.*`): its optimiser's step, batch
    size, and when it stops (epochs, minutes, epochs without a better held-out loss)."""
    check_float(f"{K}.{stage}.lr", cfg.lr, 0.0, 1.0, lo_open=True)
    check_int(f"{K}.{stage}.batch_size", cfg.batch_size, 1, batch_size_max)
    check_int(f"{K}.{stage}.max_epochs", cfg.max_epochs, 1, 10_000)
    check_float(f"{K}.{stage}.max_minutes", cfg.max_minutes, 0.0, 10_000.0, lo_open=True)
    check_int(f"{K}.{stage}.patience", cfg.patience, 1, 1000)


def _check_list_ints(key: str, values: Any, lo: int, hi: int | None = None, nonempty: bool = True) -> None:
    if not isinstance(values, (list, tuple)):
        raise ConfigError(f"{key}={values!r} must be a list of integers")
    if nonempty and len(values) == 0:
        raise ConfigError(f"{key}=[] is empty: allowed a non-empty list of integers >= {lo}")
    for v in values:
        check_int(f"{key}[...]", v, lo, hi)


@dataclass
class CollectConfig:
    """Rollouts for the world model: a policy plus Gaussian action noise of strength tau.

    Each rollout (one seed = one track) drives `burn_in` unrecorded decisions (gymnasium's
    camera zooms in during the first simulated second), then records up to `decisions`
    decisions. tau is drawn per rollout, uniform in [tau_min, tau_max]; the noise added to the
    env action is tau * [1, 0.5, 0.5] * e_t (steer, gas, brake) with e_t an AR(1) standard normal
    (correlation `noise_rho` between consecutive decisions), then clipped to the action box.
    """

    rollouts: int = 300
    seed_start: int = 20000
    extra_seeds: list[int] = field(default_factory=list)
    decisions: int = 200
    burn_in: int = 25
    tau_min: float = 0.0
    tau_max: float = 0.5
    noise_rho: float = 0.5
    policy: str = "paper_ppo"
    policy_path: str | None = None  # None: $ADVRL_PAPER_PPO or ../shared/external/ppo_carracing_xtma.pkl
    workers: int = 2
    renderer: str = "auto"  # auto: the fast renderer when it works here, else gymnasium's
    seed: int = 0  # seeds the tau draws and the noise

    def __post_init__(self):
        check_int(f"{K}.collect.rollouts", self.rollouts, 0, 1_000_000)
        check_int(f"{K}.collect.seed_start", self.seed_start, 0, 2**31 - 1)
        _check_list_ints(f"{K}.collect.extra_seeds", list(self.extra_seeds), 0, 2**31 - 1, nonempty=False)
        if self.rollouts == 0 and not self.extra_seeds:
            raise ConfigError(f"{K}.collect.rollouts=0 with no extra_seeds: allowed >= 1 rollout in all")
        check_int(f"{K}.collect.decisions", self.decisions, 2, 10_000)
        check_int(f"{K}.collect.burn_in", self.burn_in, 0, 10_000)
        check_float(f"{K}.collect.tau_min", self.tau_min, 0.0, 2.0)
        check_float(f"{K}.collect.tau_max", self.tau_max, 0.0, 2.0)
        if self.tau_max < self.tau_min:
            raise ConfigError(f"{K}.collect.tau_max={self.tau_max!r} < tau_min={self.tau_min!r}: "
                              f"allowed tau_min <= tau_max")
        check_float(f"{K}.collect.noise_rho", self.noise_rho, 0.0, 1.0, hi_open=True)
        check_choice(f"{K}.collect.policy", self.policy, POLICIES)
        check_int(f"{K}.collect.workers", self.workers, 1, 64)
        check_choice(f"{K}.collect.renderer", self.renderer, RENDERERS)
        check_int(f"{K}.collect.seed", self.seed, 0, 2**32 - 1)

    def seeds(self) -> list[int]:
        """The track seeds, in order, without repeats."""
        out = list(range(self.seed_start, self.seed_start + self.rollouts))
        for s in self.extra_seeds:
            if s not in out:
                out.append(int(s))
        return out


@dataclass
class VAEConfig:
    """Convolutional VAE on one grayscale frame resized to `resolution` (area filter)."""

    channels: list[int] = field(default_factory=lambda: [16, 32, 64, 128])
    kl_free_bits: float = 0.5  # nats per latent dimension (World Models' kl_tolerance): KL below it costs nothing
    beta: float = 1.0
    beta_warmup_steps: int = 0  # linear ramp of beta from 0 (0 = off)
    lr: float = 1e-3
    batch_size: int = 64
    max_epochs: int = 10
    max_minutes: float = 20.0
    patience: int = 3

    def __post_init__(self):
        if not isinstance(self.channels, (list, tuple)) or len(self.channels) != 4:
            raise ConfigError(f"{K}.vae.channels={self.channels!r}: allowed a list of 4 integers in 4..512")
        for c in self.channels:
            check_int(f"{K}.vae.channels[...]", c, 4, 512)
        check_float(f"{K}.vae.kl_free_bits", self.kl_free_bits, 0.0, 10.0)
        check_float(f"{K}.vae.beta", self.beta, 0.0, 100.0)
        check_int(f"{K}.vae.beta_warmup_steps", self.beta_warmup_steps, 0)
        _check_stage("vae", self)


@dataclass
class MDRNNConfig:
    """LSTM over (latent, action) with a mixture of diagonal Gaussians over the next latent."""

    hidden: int = 256
    gaussians: int = 5
    mixture: str = "per_dim"  # per_dim: one set of mixture weights per latent dimension; shared: one set
    predict: str = "delta"  # delta: component means are z_t + delta; absolute: the means themselves
    latent_input: str = "mean"  # mean: train on the posterior means; sample: on z ~ q(z|x)
    log_sigma_min: float = -6.0  # the sigma floor (soft bound of the network's output)
    log_sigma_max: float = 2.0
    seq_len: int = 32
    seq_stride: int = 8
    rollout_horizon: int = 16  # the window's last H decisions are also imagined open loop (0 = off)
    rollout_weight: float = 20.0  # weight of that open-loop latent MSE (per dim) in the loss
    batch_size: int = 32
    lr: float = 1e-3
    max_epochs: int = 20
    max_minutes: float = 15.0
    patience: int = 4

    def __post_init__(self):
        check_int(f"{K}.mdrnn.hidden", self.hidden, 8, 4096)
        check_int(f"{K}.mdrnn.gaussians", self.gaussians, 1, 64)
        check_choice(f"{K}.mdrnn.mixture", self.mixture, MIXTURES)
        check_choice(f"{K}.mdrnn.predict", self.predict, PREDICT)
        check_choice(f"{K}.mdrnn.latent_input", self.latent_input, LATENT_INPUTS)
        check_float(f"{K}.mdrnn.log_sigma_min", self.log_sigma_min, -20.0, 5.0)
        check_float(f"{K}.mdrnn.log_sigma_max", self.log_sigma_max, -10.0, 10.0)
        if self.log_sigma_max <= self.log_sigma_min:
            raise ConfigError(f"{K}.mdrnn.log_sigma_max={self.log_sigma_max!r} <= log_sigma_min="
                              f"{self.log_sigma_min!r}: allowed log_sigma_min < log_sigma_max")
        check_int(f"{K}.mdrnn.seq_len", self.seq_len, 1, 10_000)
        check_int(f"{K}.mdrnn.seq_stride", self.seq_stride, 1, 10_000)
        check_int(f"{K}.mdrnn.rollout_horizon", self.rollout_horizon, 0, 10_000)
        if self.rollout_horizon >= self.seq_len:
            raise ConfigError(f"{K}.mdrnn.rollout_horizon={self.rollout_horizon!r} >= seq_len={self.seq_len!r}: "
                              f"allowed 0 <= rollout_horizon < seq_len")
        check_float(f"{K}.mdrnn.rollout_weight", self.rollout_weight, 0.0, 1e6)
        _check_stage("mdrnn", self)


@dataclass
class DynamicsConfig:
    """g: an MLP for per-decision deltas in the car's frame, integrated with the physics' Euler rule."""

    hidden: int = 128
    layers: int = 2
    horizon: int = 10  # decisions unrolled (open loop) in the training loss
    batch_size: int = 256
    lr: float = 2e-3
    max_epochs: int = 40
    max_minutes: float = 5.0
    patience: int = 5

    def __post_init__(self):
        check_int(f"{K}.dynamics.hidden", self.hidden, 4, 4096)
        check_int(f"{K}.dynamics.layers", self.layers, 1, 16)
        check_int(f"{K}.dynamics.horizon", self.horizon, 1, 1000)
        _check_stage("dynamics", self, batch_size_max=1 << 16)


@dataclass
class DataConfig:
    """How the shards are streamed: held-out split by seed, shard cache, loader workers."""

    val_fraction: float = 0.1  # the highest seeds, this fraction of them, are held out
    val_seeds: list[int] = field(default_factory=list)  # explicit held-out seeds (overrides val_fraction)
    shard_cache: int = 8  # shards decoded and shuffled together
    num_workers: int = 0
    limit_val_batches: int = 50

    def __post_init__(self):
        check_float(f"{K}.data.val_fraction", self.val_fraction, 0.0, 0.9)
        _check_list_ints(f"{K}.data.val_seeds", list(self.val_seeds), 0, 2**31 - 1, nonempty=False)
        check_int(f"{K}.data.shard_cache", self.shard_cache, 1, 10_000)
        check_int(f"{K}.data.num_workers", self.num_workers, 0, 64)
        check_int(f"{K}.data.limit_val_batches", self.limit_val_batches, 1)


@dataclass
class EvalConfig:
    """Held-out evaluation (`evaluate_world_model`)."""

    context: int = 8  # teacher-forced decisions before a prediction starts (warms up the LSTM)
    horizons: list[int] = field(default_factory=lambda: [5, 10, 25])
    windows_per_rollout: int = 8
    sensitivity_k: int = 10
    steer_threshold: float = 0.15  # |mean true steering| over the k decisions, to count a window
    dynamics_horizon: int = 25

    def __post_init__(self):
        check_int(f"{K}.eval.context", self.context, 1, 1000)
        _check_list_ints(f"{K}.eval.horizons", list(self.horizons), 1, 1000)
        check_int(f"{K}.eval.windows_per_rollout", self.windows_per_rollout, 1, 1000)
        check_int(f"{K}.eval.sensitivity_k", self.sensitivity_k, 1, 1000)
        check_float(f"{K}.eval.steer_threshold", self.steer_threshold, 0.0, 1.0)
        check_int(f"{K}.eval.dynamics_horizon", self.dynamics_horizon, 1, 1000)


@dataclass
class WorldModelConfig:
    """world_model.*: sizes shared by data, models and checkpoints, then one group per stage."""

    frame_size: int = 96  # stored agent frames are frame_size x frame_size (the env's 96)
    resolution: int = 64  # the VAE's (and the attack's comparison) resolution, a multiple of 16
    latent: int = 32
    action_repeat: int = 2  # physics frames per decision; collect / train: must match env.action_repeat
    seed: int = 0
    device: str = "cpu"  # the Lightning accelerator the stages train on
    torch_threads: int = 1  # torch threads for training (0 = torch's default); 1 is fastest on a shared 2-core CPU
    collect: CollectConfig = field(default_factory=CollectConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    mdrnn: MDRNNConfig = field(default_factory=MDRNNConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    data: DataConfig = field(default_factory=DataConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self):
        check_int(f"{K}.frame_size", self.frame_size, 16, 1024)
        check_int(f"{K}.resolution", self.resolution, 16, 256)
        if self.resolution % 16:
            raise ConfigError(f"{K}.resolution={self.resolution!r} is not allowed: a multiple of 16 "
                              f"(e.g. 32, 48, 64, 96)")
        if self.resolution > self.frame_size:
            raise ConfigError(f"{K}.resolution={self.resolution!r} > frame_size={self.frame_size!r}: "
                              f"allowed resolution <= frame_size")
        check_int(f"{K}.latent", self.latent, 1, 1024)
        check_int(f"{K}.action_repeat", self.action_repeat, 1, 50)
        check_int(f"{K}.seed", self.seed, 0, 2**32 - 1)
        check_choice(f"{K}.device", self.device, ACCELERATORS)
        check_int(f"{K}.torch_threads", self.torch_threads, 0, 256)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> WorldModelConfig:
        """Build from a (possibly partial) plain dict; unknown keys raise `ConfigError`."""
        return _build(cls, dict(d or {}), K)


def _build(cls, d: dict, prefix: str):
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ConfigError(f"{prefix}.{unknown[0]} is not a known key: allowed {', '.join(names)}")
    kwargs = {}
    for name, value in d.items():
        sub = names[name].default_factory if names[name].default_factory is not dataclasses.MISSING else None
        if isinstance(value, dict) and sub is not None and dataclasses.is_dataclass(sub):
            kwargs[name] = _build(sub, value, f"{prefix}.{name}")
        else:
            kwargs[name] = value
    return cls(**kwargs)
