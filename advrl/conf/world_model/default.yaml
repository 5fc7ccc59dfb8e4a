# world_model.*: the attacker's world model (advrl/world_model/, schema: advrl/world_model/config.py).
# Plain functions for the tasks: data.collect(cfg, out_dir), train.train_world_model(cfg, data_dir,
# out_dir), train.evaluate_world_model(checkpoint_dir, data_dir, seeds).
frame_size: 96          # stored agent frames are 96x96 (the env's); data and checkpoints are checked against it
resolution: 64          # the VAE's resolution (area-resized); predicted frames and targets are compared at it
latent: 32
action_repeat: 2        # the world model's: collect / train need env.action_repeat equal to it; the attack checks its checkpoint was trained at it
seed: 0
device: cpu             # cpu | auto | gpu | cuda (the Lightning accelerator of the trainings)
torch_threads: 1        # torch threads while training (0 = torch's default); 2 oversubscribes a shared 2-core CPU

collect:
  rollouts: 300         # seeds seed_start .. seed_start + rollouts - 1 (one track each), plus extra_seeds
  seed_start: 20000
  extra_seeds: []
  decisions: 200        # recorded decisions per rollout (8 s at action repeat 2)
  burn_in: 25           # unrecorded decisions first (the camera's zoom-in, first simulated second)
  tau_min: 0.0          # per-rollout noise strength ~ U[tau_min, tau_max];
  tau_max: 0.5          #   noise = tau * [1, 0.5, 0.5] * AR(1) N(0, 1) on (steer, gas, brake)
  noise_rho: 0.5        # AR(1) correlation of the noise between decisions
  policy: paper_ppo     # paper_ppo | a2c (our agent) | random | straight | weave
  policy_path: null     # null: $ADVRL_PAPER_PPO or ../shared/external/ppo_carracing_xtma.pkl (a2c: advrl/assets/policy_a2c.pt)
  workers: 2            # processes, each with its own env
  renderer: auto        # auto (fast when it works) | fast | gymnasium
  seed: 0               # tau draws and noise

vae:
  channels: [16, 32, 64, 128]   # encoder conv widths (decoder mirrors them); [32, 64, 128, 256] = World Models
  kl_free_bits: 0.5     # nats per latent dimension below which the KL costs nothing (anti posterior collapse)
  beta: 1.0
  beta_warmup_steps: 0
  lr: 0.001
  batch_size: 64
  max_epochs: 10
  max_minutes: 20.0
  patience: 3

mdrnn:
  hidden: 256
  gaussians: 5
  mixture: per_dim      # per_dim | shared (mixture weights per latent dimension, or one set)
  predict: delta        # delta (means = z_t + delta) | absolute
  latent_input: mean    # mean | sample (train on posterior means or samples)
  log_sigma_min: -6.0   # sigma floor (soft bound)
  log_sigma_max: 2.0
  seq_len: 32
  seq_stride: 8
  rollout_horizon: 16   # > 0: the window's last H decisions are also imagined open loop (means fed back)
  rollout_weight: 20.0  #   and their latent MSE, times this weight, joins the NLL (0 = NLL only)
  batch_size: 32
  lr: 0.001
  max_epochs: 20
  max_minutes: 15.0
  patience: 4

dynamics:
  hidden: 128
  layers: 2
  horizon: 10           # open-loop decisions in the training loss
  batch_size: 256
  lr: 0.002
  max_epochs: 40
  max_minutes: 5.0
  patience: 5

data:
  val_fraction: 0.1     # held out by seed: the highest seeds
  val_seeds: []         # or explicit held-out seeds
  shard_cache: 8        # shards decoded and shuffled together
  num_workers: 0
  limit_val_batches: 50

eval:
  context: 8            # teacher-forced decisions before predictions are scored
  horizons: [5, 10, 25]
  windows_per_rollout: 8
  sensitivity_k: 10
  steer_threshold: 0.15 # |mean true steering| over the k decisions for a window to count
  dynamics_horizon: 25

# Where the attack (and task=eval_world_model) loads the world model from: the shipped one.
checkpoint: null                     # null: the shipped advrl/assets/world_model; asset:<name>: advrl/assets/<name> (world_model=paper_r1)
data_dir: data/world_model/default   # task=collect writes here; task=train_world_model reads it
