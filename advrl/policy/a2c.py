"""A2C for the Beta actor-critic, as a Lightning module; the whole update is in `training_step`.

One training step = one update:

1. roll the current policy out for ``n_steps`` decisions in ``num_envs`` synchronous parallel envs
   (a gymnasium vector env; ``vector="async"`` runs each env in its own process), sampling
   ``a ~ Beta(alpha, beta)`` in [0, 1]^3 and stepping the envs with ``a * [2, 1, 1] + [-1, 0, 0]``;
2. GAE(lambda) advantages and returns from the rewards (times ``reward_scale``) and the values,
   bootstrapped from the value of the last observation (and of the final observation of an episode
   that was truncated rather than terminated);
3. loss = policy-gradient loss + ``vf_coef`` * value loss - ``ent_coef`` * entropy, one gradient
   step with the gradient norm clipped to ``max_grad_norm`` (Adam or RMSprop).

During the first ``value_warmup_updates`` updates only the value head learns (policy loss and
entropy weighted 0): a warm start from behaviour cloning has a policy but no useful critic.

Env per worker: `advrl.envs.wrappers.make_agent_env` (action repeat, gray, 4-frame stack), then
`NoProgressTruncation` (ends an episode after ``no_progress_patience`` decisions without a new
road tile, as the paper's PPO training did), then `RecordEpisodeStatistics` under the key
``episode_decisions`` (raw env return; length in decisions). Logged (TensorBoard / CSV):
``episode/return`` for every finished episode, ``train/policy_loss``, ``train/value_loss``,
``train/entropy``, ``train/grad_norm``, ``train/env_fps`` (physics frames per second) and
``train/env_frames``; `episode_returns` keeps (env frames, return) pairs for a plain CSV.

Lightning: manual optimisation (``automatic_optimization = False``); the "dataset" is an endless
stream of update indices, so ``Trainer(max_steps=...)`` sets the number of updates. Checkpoints
hold the weights, the optimiser and the counters (updates, env frames); ``trainer.fit(module,
ckpt_path=...)`` resumes them. The envs' state cannot be checkpointed (Box2D worlds): a resumed
run starts new episodes (from seeds ``seed + 1000 * resumes + i``), so its first logged returns
belong to episodes that began after the resume.
"""

from __future__ import annotations

import functools
import itertools
import time

import gymnasium as gym
import lightning as L
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers import RecordEpisodeStatistics
from torch.distributions import Beta
from torch.utils.data import DataLoader, IterableDataset

from advrl.envs.wrappers import make_agent_env
from advrl.policy.networks import BetaActorCritic, to_env_action

BETA_EPS = 1e-4  # samples are kept inside (eps, 1 - eps) so their log-density stays finite
STATS_KEY = "episode_decisions"


class NoProgressTruncation(gym.Wrapper):
    """Truncate an episode after `patience` decisions with no positive reward (no new tile)."""

    def __init__(self, env: gym.Env, patience: int):
        super().__init__(env)
        self.patience = int(patience)
        self._since = 0

    def reset(self, **kwargs):
        self._since = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._since = 0 if reward > 0 else self._since + 1
        if self.patience > 0 and self._since >= self.patience and not terminated:
            truncated = True
            info["no_progress"] = True
        return obs, reward, terminated, truncated, info


def make_train_env(action_repeat: int, renderer: str, frame_stack: int, no_progress_patience: int) -> gym.Env:
    env = make_agent_env(action_repeat, renderer, frame_stack=frame_stack)
    env = NoProgressTruncation(env, no_progress_patience)
    return RecordEpisodeStatistics(env, stats_key=STATS_KEY)


def make_vector_env(num_envs: int, vector: str, **env_kwargs) -> gym.vector.VectorEnv:
    fns = [functools.partial(make_train_env, **env_kwargs) for _ in range(num_envs)]
    if vector == "async":
        return gym.vector.AsyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
    if vector == "sync":
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
    raise ValueError(f"vector={vector!r}: allowed async, sync")


def _frames_simulated(info: dict, num_envs: int, default: int) -> int:
    """Physics frames of one vector step (an env that just ended reports them in final_info)."""
    total = 0
    final = info.get("final_info", {})
    for i in range(num_envs):
        if "_final_info" in info and info["_final_info"][i] and "frames" in final:
            total += int(final["frames"][i])
        elif "_frames" in info and info["_frames"][i]:
            total += int(info["frames"][i])
        else:
            total += default
    return total


class _Updates(IterableDataset):
    """An endless stream of update indices: the data is collected inside `training_step`."""

    def __iter__(self):
        return itertools.count()


class A2C(L.LightningModule):
    def __init__(
        self,
        num_envs: int = 2,
        n_steps: int = 16,
        action_repeat: int = 2,
        frame_stack: int = 4,
        renderer: str = "gymnasium",
        vector: str = "async",
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        lr: float = 3e-4,
        optimizer: str = "adam",
        ent_coef: float = 0.0,
        vf_coef: float = 0.5,
        max_grad_norm: float = 0.5,
        reward_scale: float = 0.1,
        normalize_advantages: bool = False,
        value_warmup_updates: int = 0,
        no_progress_patience: int = 100,
        seed: int = 0,
    ):
        super().__init__()
        self.save_hyperparameters()
        self.automatic_optimization = False
        self.net = BetaActorCritic(in_frames=frame_stack)
        self.envs = None
        self._obs = None
        # Counters saved in checkpoints (buffers move with the module and land in its state dict).
        self.register_buffer("env_frames", torch.zeros((), dtype=torch.long))
        self.register_buffer("resumes", torch.zeros((), dtype=torch.long))
        self._resumed = False

    # --- weights -------------------------------------------------------------------------------
    def load_policy_weights(self, state_dict: dict) -> None:
        """Warm start (e.g. from behaviour cloning): copy a BetaActorCritic state dict into `net`."""
        self.net.load_state_dict(state_dict)

    # --- envs ----------------------------------------------------------------------------------
    def _start_envs(self) -> None:
        hp = self.hparams
        if self.envs is None:
            self.envs = make_vector_env(
                hp.num_envs,
                hp.vector,
                action_repeat=hp.action_repeat,
                renderer=hp.renderer,
                frame_stack=hp.frame_stack,
                no_progress_patience=hp.no_progress_patience,
            )
        # Fresh episodes; a resumed run uses new seeds so it does not replay the first episodes.
        obs, _ = self.envs.reset(seed=int(hp.seed + 1000 * int(self.resumes)))
        self._obs = obs
        self._t_last = time.perf_counter()

    def on_fit_end(self) -> None:
        self.close_envs()

    def teardown(self, stage: str) -> None:
        self.close_envs()

    def close_envs(self) -> None:
        if self.envs is not None:
            self.envs.close()
            self.envs = None

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        # Runs before the counters are restored; they are incremented in on_train_start.
        self._resumed = True

    def on_train_start(self) -> None:
        if self._resumed:
            self.resumes += 1
            self._resumed = False
        self._start_envs()

    # --- Lightning plumbing --------------------------------------------------------------------
    def train_dataloader(self):
        return DataLoader(_Updates(), batch_size=None)

    def configure_optimizers(self):
        hp = self.hparams
        if hp.optimizer == "adam":
            return torch.optim.Adam(self.net.parameters(), lr=hp.lr, eps=1e-5)
        if hp.optimizer == "rmsprop":
            return torch.optim.RMSprop(self.net.parameters(), lr=hp.lr, alpha=0.99, eps=1e-5)
        raise ValueError(f"optimizer={hp.optimizer!r}: allowed adam, rmsprop")

    # --- one update ------------------------------------------------------------------------------
    @torch.no_grad()
    def _value(self, obs: np.ndarray) -> torch.Tensor:
        return self.net(torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=self.device))[2]

    @torch.no_grad()
    def collect_rollout(self) -> dict:
        """n_steps decisions in every env with the current (stochastic) policy."""
        hp = self.hparams
        T, N = hp.n_steps, hp.num_envs
        obs_buf = np.zeros((T, N, *self._obs.shape[1:]), dtype=np.float32)
        act_buf = torch.zeros(T, N, 3, device=self.device)
        rew_buf = torch.zeros(T, N, device=self.device)
        done_buf = torch.zeros(T, N, device=self.device)
        val_buf = torch.zeros(T, N, device=self.device)
        finished = []
        frames = 0
        for t in range(T):
            obs_buf[t] = self._obs
            alpha, beta, value = self.net(torch.as_tensor(self._obs, device=self.device))
            a01 = Beta(alpha, beta).sample().clamp(BETA_EPS, 1 - BETA_EPS)
            next_obs, reward, terminated, truncated, info = self.envs.step(to_env_action(a01).cpu().numpy())
            reward = torch.as_tensor(reward, dtype=torch.float32, device=self.device) * hp.reward_scale
            # A truncated episode (time limit, no progress) did not end: bootstrap from its last obs.
            for i in np.flatnonzero(truncated & ~terminated):
                reward[i] += hp.gamma * self._value(info["final_obs"][i][None])[0]
            if "final_info" in info and STATS_KEY in info["final_info"]:
                stats, mask = info["final_info"][STATS_KEY], info["final_info"][f"_{STATS_KEY}"]
                finished += [float(r) for r in stats["r"][mask]]
            frames += _frames_simulated(info, N, hp.action_repeat)
            act_buf[t] = a01
            rew_buf[t] = reward
            done_buf[t] = torch.as_tensor(terminated | truncated, dtype=torch.float32, device=self.device)
            val_buf[t] = value
            self._obs = next_obs
        last_value = self._value(self._obs)
        return dict(
            obs=obs_buf, actions=act_buf, rewards=rew_buf, dones=done_buf, values=val_buf,
            last_value=last_value, finished=finished, frames=frames,
        )  # fmt: skip

    def gae(self, rewards, values, dones, last_value):
        """GAE(lambda): advantages and returns (T, N). dones[t] = the episode ended at step t."""
        hp = self.hparams
        advantages = torch.zeros_like(rewards)
        running = torch.zeros_like(last_value)
        next_value = last_value
        for t in reversed(range(rewards.shape[0])):
            not_done = 1.0 - dones[t]
            delta = rewards[t] + hp.gamma * next_value * not_done - values[t]
            running = delta + hp.gamma * hp.gae_lambda * not_done * running
            advantages[t] = running
            next_value = values[t]
        return advantages, advantages + values

    def training_step(self, batch, batch_idx):
        hp = self.hparams
        opt = self.optimizers()
        t0 = time.perf_counter()
        ro = self.collect_rollout()
        t_collect = time.perf_counter() - t0
        advantages, returns = self.gae(ro["rewards"], ro["values"], ro["dones"], ro["last_value"])

        # The loss, with gradients, on all T * N samples at once.
        obs = torch.as_tensor(ro["obs"], device=self.device).flatten(0, 1)
        actions = ro["actions"].flatten(0, 1)
        advantages, returns = advantages.flatten(), returns.flatten()
        if hp.normalize_advantages and advantages.numel() > 1:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        alpha, beta, value = self.net(obs)
        dist = Beta(alpha, beta)
        log_prob = dist.log_prob(actions).sum(-1)
        entropy = dist.entropy().sum(-1).mean()
        policy_loss = -(advantages.detach() * log_prob).mean()
        value_loss = 0.5 * (returns.detach() - value).pow(2).mean()
        warmup = self.global_step < hp.value_warmup_updates
        pg_weight = 0.0 if warmup else 1.0
        loss = pg_weight * (policy_loss - hp.ent_coef * entropy) + hp.vf_coef * value_loss

        opt.zero_grad()
        self.manual_backward(loss)
        grad_norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), hp.max_grad_norm)
        opt.step()

        # Logging.
        self.env_frames += ro["frames"]
        now = time.perf_counter()
        fps = ro["frames"] / max(now - self._t_last, 1e-9)
        self._t_last = now
        log = dict(on_step=True, on_epoch=False, batch_size=1)
        self.log("train/loss", loss.detach(), prog_bar=False, **log)
        self.log("train/policy_loss", policy_loss.detach(), **log)
        self.log("train/value_loss", value_loss.detach(), **log)
        self.log("train/entropy", entropy.detach(), **log)
        self.log("train/grad_norm", grad_norm.detach(), **log)
        self.log("train/env_frames", float(self.env_frames), **log)
        self.log("train/env_fps", fps, prog_bar=True, **log)
        self.log("train/collect_s", t_collect, **log)
        self.log("train/value_warmup", float(warmup), **log)
        if ro["finished"]:
            # Every finished episode goes to the loggers at this step (self.log would keep one value
            # per logging interval); the progress bar shows the mean of this update's episodes.
            self.log(
                "train/episode_return", float(np.mean(ro["finished"])), prog_bar=True, logger=False, **log
            )
            for r in ro["finished"]:
                for logger in self.loggers:
                    logger.log_metrics(
                        {"episode/return": r, "episode/env_frames": float(self.env_frames)},
                        step=self.global_step,
                    )
            self.episode_returns.extend((int(self.env_frames), r) for r in ro["finished"])
        return loss.detach()

    @property
    def episode_returns(self) -> list:
        """(env frames so far, return) of every episode finished in this process."""
        if not hasattr(self, "_episode_returns"):
            self._episode_returns = []
        return self._episode_returns
