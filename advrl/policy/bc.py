"""Behaviour cloning of the privileged expert into the image policy (with DAgger rounds).

Data: `collect_rollouts` drives episodes in ``workers`` processes. Each decision the expert
(`advrl.policy.expert.PurePursuitExpert`, which reads the track and the car state) gives its clean
action, which is the label; the action executed is, with probability ``beta``, the expert's and
otherwise the student's (DAgger mixing; ``beta = 1`` in the first round), plus Gaussian noise held
for a few decisions, so the data holds the recovery states a pure copy of the expert never visits.

Storage: an episode keeps only its newest frame per decision as uint8 luma (96 x 96);
`RolloutDataset` rebuilds the 4-frame stacks, padded with the episode's first frame exactly as
`make_agent_env` pads at reset. It also returns the discounted return-to-go (rewards times
``reward_scale``) as a target for the value head, so an A2C fine-tune starts with a critic.

Loss (`BehaviourCloning`): ``nll_coef * -log Beta(a* | alpha, beta)`` (the expert action a* in
Beta space, clamped into (eps, 1 - eps)) ``+ mse_coef * |mean - a*|^2 + value_coef * (v - G)^2``.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
from dataclasses import dataclass

import lightning as L
import numpy as np
import torch
from torch.distributions import Beta
from torch.utils.data import Dataset
from tqdm.auto import tqdm

from advrl.geometry.gray import gray_to_uint8, uint8_to_gray
from advrl.policy.networks import BetaActorCritic, from_env_action

ACTION_LOW = np.array([-1.0, 0.0, 0.0], dtype=np.float32)
ACTION_HIGH = np.array([1.0, 1.0, 1.0], dtype=np.float32)


# --- data collection -------------------------------------------------------------------------------
@dataclass
class Episode:
    frames: np.ndarray  # (T, 96, 96) uint8: the newest frame of each decision's observation
    actions: np.ndarray  # (T, 3) float32: the expert's clean action (the label)
    rewards: np.ndarray  # (T,) float32: env reward of each decision
    seed: int
    expert_fraction: float  # share of decisions that executed the expert's action

    @property
    def ret(self) -> float:
        return float(self.rewards.sum())


_WORKER: dict = {}


def _init_worker(action_repeat, renderer, frame_stack, student_state, expert_params) -> None:
    import advrl  # noqa: F401  (registers the env in a spawned process)
    from advrl.envs.wrappers import make_agent_env
    from advrl.policy.expert import ExpertParams, PurePursuitExpert

    torch.set_num_threads(1)
    _WORKER["env"] = make_agent_env(action_repeat, renderer, frame_stack=frame_stack)
    _WORKER["expert"] = PurePursuitExpert(ExpertParams(**(expert_params or {})))
    student = None
    if student_state is not None:
        student = BetaActorCritic(in_frames=frame_stack)
        student.load_state_dict(student_state)
        student.eval()
    _WORKER["student"] = student


def _run_episode(job: tuple) -> Episode:
    seed, beta, noise_std, noise_hold = job
    env, expert, student = _WORKER["env"], _WORKER["expert"], _WORKER["student"]
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=int(seed))
    expert._track_id = None  # new track
    frames, actions, rewards = [], [], []
    n_expert = 0
    noise = np.zeros(3, dtype=np.float32)
    scale = np.array([1.0, 0.5, 0.5], dtype=np.float32) * noise_std
    t = 0
    while True:
        label = expert.act(env)
        if student is None or rng.random() < beta:
            executed = label
            n_expert += 1
        else:
            executed = student.act_np(obs)
        if noise_hold > 0 and t % noise_hold == 0:
            noise = rng.normal(0.0, 1.0, size=3).astype(np.float32) * scale
        executed = np.clip(executed + noise, ACTION_LOW, ACTION_HIGH)
        frames.append(gray_to_uint8(obs[-1]))
        actions.append(label)
        obs, reward, terminated, truncated, _ = env.step(executed)
        rewards.append(reward)
        t += 1
        if terminated or truncated:
            break
    return Episode(
        frames=np.stack(frames),
        actions=np.stack(actions).astype(np.float32),
        rewards=np.asarray(rewards, dtype=np.float32),
        seed=int(seed),
        expert_fraction=n_expert / max(t, 1),
    )


def collect_rollouts(
    seeds,
    action_repeat: int = 2,
    renderer: str = "gymnasium",
    frame_stack: int = 4,
    noise_std: float = 0.2,
    noise_hold: int = 4,
    student: BetaActorCritic | None = None,
    beta: float = 1.0,
    workers: int = 2,
    expert_params: dict | None = None,
    desc: str = "expert rollouts",
) -> list[Episode]:
    """Episodes on `seeds` in `workers` processes (0: in this process), with a tqdm bar.

    Each episode's noise std is drawn uniformly in [0, noise_std] (so some episodes are clean).
    """
    student_state = (
        None if student is None else {k: v.detach().cpu() for k, v in student.state_dict().items()}
    )
    init = (action_repeat, renderer, frame_stack, student_state, expert_params)
    rng = np.random.default_rng(int(seeds[0]) if len(seeds) else 0)
    jobs = [(int(s), float(beta), float(rng.uniform(0.0, noise_std)), int(noise_hold)) for s in seeds]
    bar = tqdm(total=len(jobs), desc=desc, unit="ep")
    episodes = []
    if workers <= 0:
        _init_worker(*init)
        for job in jobs:
            episodes.append(_run_episode(job))
            bar.update(1)
            bar.set_postfix(ret=f"{episodes[-1].ret:.0f}")
    else:
        # fork where there is one: spawn would re-import the caller's __main__ (scripts without a guard).
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=init) as ex:
            for ep in ex.map(_run_episode, jobs):
                episodes.append(ep)
                bar.update(1)
                bar.set_postfix(ret=f"{ep.ret:.0f}")
    bar.close()
    return episodes


# --- dataset ---------------------------------------------------------------------------------------
class RolloutDataset(Dataset):
    """(obs (4, 96, 96) float32, expert action (3,), return-to-go ()) for every decision of `episodes`."""

    def __init__(
        self, episodes: list[Episode], frame_stack: int = 4, gamma: float = 0.99, reward_scale: float = 0.1
    ):
        self.episodes = episodes
        self.frame_stack = frame_stack
        self.index = np.concatenate(
            [np.stack([np.full(len(e.actions), i), np.arange(len(e.actions))], 1) for i, e in enumerate(episodes)]
        ) if episodes else np.zeros((0, 2), dtype=np.int64)  # fmt: skip
        self.returns = [self._returns_to_go(e.rewards * reward_scale, gamma) for e in episodes]

    @staticmethod
    def _returns_to_go(rewards: np.ndarray, gamma: float) -> np.ndarray:
        out = np.zeros_like(rewards)
        running = 0.0
        for t in range(len(rewards) - 1, -1, -1):
            running = rewards[t] + gamma * running
            out[t] = running
        return out

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, k: int):
        i, t = self.index[k]
        ep = self.episodes[i]
        idx = np.clip(np.arange(t - self.frame_stack + 1, t + 1), 0, None)  # pad with the first frame
        obs = uint8_to_gray(ep.frames[idx])
        return torch.from_numpy(obs), torch.from_numpy(ep.actions[t]), torch.tensor(self.returns[i][t])


# --- the Lightning module --------------------------------------------------------------------------
class BehaviourCloning(L.LightningModule):
    """Fits `net` (a BetaActorCritic) to expert actions; see the module docstring for the loss."""

    def __init__(
        self,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        nll_coef: float = 1.0,
        mse_coef: float = 1.0,
        value_coef: float = 0.5,
        action_eps: float = 0.01,
        frame_stack: int = 4,
    ):
        super().__init__()
        self.save_hyperparameters()
        self.net = BetaActorCritic(in_frames=frame_stack)

    def losses(self, batch) -> dict:
        hp = self.hparams
        obs, action, ret = batch
        target = from_env_action(action).clamp(hp.action_eps, 1.0 - hp.action_eps)
        alpha, beta, value = self.net(obs)
        nll = -Beta(alpha, beta).log_prob(target).sum(-1).mean()
        mse = (alpha / (alpha + beta) - target).pow(2).sum(-1).mean()
        value_loss = (value - ret).pow(2).mean()
        loss = hp.nll_coef * nll + hp.mse_coef * mse + hp.value_coef * value_loss
        steer_mae = (alpha[:, 0] / (alpha[:, 0] + beta[:, 0]) - target[:, 0]).abs().mean() * 2.0  # env units
        return dict(loss=loss, nll=nll, mse=mse, value_loss=value_loss, steer_mae=steer_mae)

    def training_step(self, batch, batch_idx):
        out = self.losses(batch)
        for k, v in out.items():
            self.log(
                f"bc/train_{k}", v.detach(), prog_bar=k in ("loss", "steer_mae"), batch_size=len(batch[0])
            )
        return out["loss"]

    def validation_step(self, batch, batch_idx):
        out = self.losses(batch)
        for k, v in out.items():
            self.log(f"bc/val_{k}", v, prog_bar=k in ("loss", "steer_mae"), batch_size=len(batch[0]))

    def configure_optimizers(self):
        return torch.optim.Adam(
            self.net.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay
        )
