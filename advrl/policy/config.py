"""Config schemas of the policy group: which policy to load, and how ours is trained.

`PolicyConfig` (``conf/policy/a2c.yaml``, ``conf/policy/paper_ppo.yaml``) says which policy the
tasks use; `PolicyTrainConfig` holds every hyper-parameter of `advrl.policy.train.train_policy`
(expert -> behaviour cloning with DAgger rounds -> A2C fine-tune). Both validate their values in
``__post_init__`` and raise ``ValueError("policy.train.<key>=<value> ...: allowed ...")``.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from advrl.config.checks import ConfigError, check_choice, check_float, check_int
from advrl.envs.car_racing import RENDERERS

POLICY_NAMES = ("a2c", "paper_ppo", "custom")
ARCHS = ("paper_beta_cnn",)
GRAY_DTYPES = ("float32", "float64")
ASSET_CHECKPOINT = Path(__file__).resolve().parents[1] / "assets" / "policy_a2c.pt"


def _bad(prefix: str, key: str, value, allowed: str) -> ConfigError:
    return ConfigError(f"{prefix}.{key}={value!r} is not allowed: {allowed}")


@dataclass
class PolicyConfig:
    """Which driving policy to use. ``checkpoint=None`` means its default file (see `checkpoint_path`)."""

    name: str = "a2c"
    checkpoint: str | None = None
    arch: str = "paper_beta_cnn"
    action_repeat: int = 2  # the action repeat it was trained at (paper_ppo: 8)
    frame_stack: int = 4
    # Grayscale precision of evaluate_policy's observations: float32 is the project's env;
    # float64 (cast to float32) is the official code's rgb2gray and reproduces its README numbers.
    eval_gray_dtype: str = "float32"
    # policy=custom: the class or factory of your policy and its keyword arguments (advrl.policy.custom)
    _target_: str | None = None
    args: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        p = "policy"
        check_choice(f"{p}.name", self.name, POLICY_NAMES)
        check_choice(f"{p}.arch", self.arch, ARCHS)
        check_int(f"{p}.action_repeat", self.action_repeat, 1, 50)
        check_int(f"{p}.frame_stack", self.frame_stack, 1, 16)
        check_choice(f"{p}.eval_gray_dtype", self.eval_gray_dtype, GRAY_DTYPES)

    def checkpoint_path(self) -> Path | None:
        """The checkpoint file: the configured one, else the package asset (a2c) or the paper's PPO
        file (`advrl.utils.install.paper_ppo_file`; a custom policy: none unless configured)."""
        if self.checkpoint:
            return Path(os.path.expanduser(self.checkpoint))
        if self.name == "custom":
            return None
        if self.name == "a2c":
            return ASSET_CHECKPOINT
        from advrl.utils.install import paper_ppo_file  # $ADVRL_PAPER_PPO, else beside the checkout or here

        return paper_ppo_file("policy.checkpoint")


@dataclass
class PolicyTrainConfig:
    """Hyper-parameters of `train_policy`; ranges are checked in ``__post_init__``."""

    seed: int = 0
    device: str = "cpu"
    torch_threads: int = 1  # 1 is fastest on a shared 2-core machine (the envs run in other processes)
    workers: int = 2  # processes for rollouts (expert data) and vector envs (A2C)
    action_repeat: int = 2
    frame_stack: int = 4
    renderer: str = "gymnasium"
    # --- stage 1: expert data + behaviour cloning (+ DAgger rounds) ---
    bc: bool = True
    expert_episodes: int = 40
    expert_seed: int = 100_000  # episode seeds expert_seed, expert_seed + 1, ... (never the eval seeds)
    expert_noise_std: float = 0.3  # per-episode noise std drawn in [0, this] (steer; gas/brake half)
    expert_noise_hold: int = 4  # decisions each noise sample is held
    dagger_rounds: int = 2
    dagger_episodes: int = 20
    dagger_beta: float = 0.5  # probability of executing the expert's action in DAgger rounds
    bc_epochs: int = 6  # epochs on the first dataset
    dagger_epochs: int = 3  # epochs after each DAgger round (on all data so far)
    bc_batch_size: int = 64
    bc_lr: float = 1e-3
    bc_weight_decay: float = 0.0
    bc_nll_coef: float = 1.0
    bc_mse_coef: float = 1.0
    bc_value_coef: float = 0.5
    bc_action_eps: float = 0.01
    bc_val_fraction: float = 0.1  # share of episodes held out for validation
    bc_round_eval_episodes: int = 2  # quick check of the student after each round (seeds 90000+)
    # --- stage 2: A2C (fine-tune from BC, or from scratch when bc is false / a2c_init='scratch') ---
    a2c: bool = True
    a2c_init: str = "bc"  # bc | scratch | a path to a policy checkpoint
    a2c_updates: int = 1500
    a2c_num_envs: int = 2
    a2c_n_steps: int = 16
    a2c_lr: float = 3e-5
    a2c_optimizer: str = "adam"
    a2c_gamma: float = 0.99
    a2c_gae_lambda: float = 0.95
    a2c_ent_coef: float = 0.0
    a2c_vf_coef: float = 0.5
    a2c_max_grad_norm: float = 0.5
    a2c_reward_scale: float = 0.1
    a2c_normalize_advantages: bool = False
    a2c_value_warmup_updates: int = 100
    a2c_no_progress_patience: int = 100  # decisions without a new tile that end an episode (0: never)
    a2c_vector: str = "async"
    a2c_checkpoint_every: int = 250  # updates between Lightning checkpoints (0: none)
    a2c_max_minutes: float = 0.0  # wall-clock budget of the A2C stage (0: only a2c_updates limits it)
    # --- evaluation of the result ---
    eval_seed: int = 10_000
    eval_episodes: int = 20

    def __post_init__(self):
        p = "policy.train"
        ints = {
            "torch_threads": (1, 64), "workers": (0, 64), "action_repeat": (1, 50), "frame_stack": (1, 16),
            "expert_episodes": (1, 100_000), "expert_noise_hold": (1, 1000), "dagger_rounds": (0, 100),
            "dagger_episodes": (1, 100_000), "bc_epochs": (1, 10_000), "dagger_epochs": (1, 10_000),
            "bc_batch_size": (1, 65_536), "a2c_updates": (0, 10_000_000), "a2c_num_envs": (1, 256),
            "a2c_n_steps": (1, 10_000), "a2c_value_warmup_updates": (0, 10_000_000),
            "a2c_no_progress_patience": (0, 100_000), "a2c_checkpoint_every": (0, 10_000_000),
            "eval_episodes": (0, 100_000), "bc_round_eval_episodes": (0, 1000),
        }  # fmt: skip
        floats = {
            "expert_noise_std": (0.0, 2.0), "dagger_beta": (0.0, 1.0), "bc_lr": (1e-8, 1.0),
            "bc_weight_decay": (0.0, 1.0), "bc_nll_coef": (0.0, 100.0), "bc_mse_coef": (0.0, 1000.0),
            "bc_value_coef": (0.0, 100.0), "bc_action_eps": (1e-6, 0.2), "bc_val_fraction": (0.0, 0.5),
            "a2c_lr": (1e-8, 1.0), "a2c_gamma": (0.0, 1.0), "a2c_gae_lambda": (0.0, 1.0),
            "a2c_ent_coef": (0.0, 10.0), "a2c_vf_coef": (0.0, 100.0), "a2c_max_grad_norm": (1e-6, 1e6),
            "a2c_reward_scale": (1e-6, 1e3),
            "a2c_max_minutes": (0.0, 1e6),
        }  # fmt: skip
        for key, (lo, hi) in ints.items():
            check_int(f"{p}.{key}", getattr(self, key), lo, hi)
        for key, (lo, hi) in floats.items():
            check_float(f"{p}.{key}", getattr(self, key), lo, hi)
        for key in ("seed", "expert_seed", "eval_seed"):
            check_int(f"{p}.{key}", getattr(self, key), 0)
        for key in ("bc", "a2c", "a2c_normalize_advantages"):
            check_choice(f"{p}.{key}", getattr(self, key), (True, False))
        check_choice(f"{p}.renderer", self.renderer, RENDERERS)
        check_choice(f"{p}.a2c_optimizer", self.a2c_optimizer, ("adam", "rmsprop"))
        check_choice(f"{p}.a2c_vector", self.a2c_vector, ("async", "sync"))
        if not isinstance(self.a2c_init, str) or not self.a2c_init:
            raise _bad(p, "a2c_init", self.a2c_init, "bc, scratch, or a checkpoint path")
        if self.a2c_init == "bc" and self.a2c and not self.bc:
            raise _bad(
                p, "a2c_init", self.a2c_init, "scratch or a checkpoint path when policy.train.bc=false"
            )
        if not self.bc and not self.a2c:
            raise _bad(p, "a2c", self.a2c, "true when policy.train.bc=false (nothing would be trained)")
        if not isinstance(self.device, str) or not (
            self.device in ("cpu", "cuda", "mps", "auto") or self.device.startswith("cuda:")
        ):
            raise _bad(p, "device", self.device, "cpu, cuda, cuda:N, mps, auto")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> PolicyTrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"policy.train: unknown keys {unknown}; allowed: {', '.join(sorted(known))}")
        return cls(**d)


__all__ = ["PolicyConfig", "PolicyTrainConfig", "POLICY_NAMES", "ASSET_CHECKPOINT"]
