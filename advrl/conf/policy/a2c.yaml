# Our policy: the paper's Beta actor-critic CNN trained by advrl.policy.train.train_policy
# (privileged expert -> behaviour cloning + DAgger -> A2C fine-tune). Schema: advrl.policy.config.
name: a2c
checkpoint: null  # null: the shipped advrl/assets/policy_a2c.pt
arch: paper_beta_cnn
action_repeat: 2  # the action repeat it was trained at (loading refuses another env.action_repeat)
frame_stack: 4
eval_gray_dtype: float32
train:  # PolicyTrainConfig
  seed: ${seed}  # seeds everything (torch, numpy, envs)
  device: cpu  # cpu | cuda | cuda:N | mps | auto
  torch_threads: 1  # intra-op threads of the learner (1 is fastest on a shared 2-core machine)
  workers: 2  # processes for expert/DAgger rollouts
  action_repeat: ${env.action_repeat}
  frame_stack: ${env.frame_stack}
  renderer: ${env.renderer}  # the shipped policy was trained with env.renderer=gymnasium
  bc: true  # stage 1: behaviour cloning of the privileged expert (+ DAgger rounds)
  expert_episodes: 40
  expert_seed: 100000  # episode seeds of the training data start here (never the eval seeds)
  expert_noise_std: 0.3  # per-episode action noise std drawn in [0, this] (steer; gas/brake get half)
  expert_noise_hold: 4
  dagger_rounds: 2
  dagger_episodes: 20
  dagger_beta: 0.5  # P(execute the expert's action) in DAgger rounds; else the student's
  bc_epochs: 6
  dagger_epochs: 3
  bc_batch_size: 64
  bc_lr: 0.001
  bc_weight_decay: 0.0
  bc_nll_coef: 1.0
  bc_mse_coef: 1.0
  bc_value_coef: 0.5
  bc_action_eps: 0.01
  bc_val_fraction: 0.1
  bc_round_eval_episodes: 2
  a2c: true  # stage 2: A2C fine-tune (or from scratch)
  a2c_init: bc  # bc | scratch | path to a policy checkpoint
  a2c_updates: 1500  # one update = a2c_n_steps decisions in each of a2c_num_envs envs
  a2c_num_envs: 2
  a2c_n_steps: 16
  a2c_lr: 3.0e-05
  a2c_optimizer: adam
  a2c_gamma: 0.99
  a2c_gae_lambda: 0.95
  a2c_ent_coef: 0.0
  a2c_vf_coef: 0.5
  a2c_max_grad_norm: 0.5
  a2c_reward_scale: 0.1
  a2c_normalize_advantages: false
  a2c_value_warmup_updates: 100  # first updates train the critic only
  a2c_no_progress_patience: 100  # decisions without a new tile that end a training episode (0: never)
  a2c_vector: async
  a2c_checkpoint_every: 250
  a2c_max_minutes: 0.0  # wall-clock budget of the A2C stage (0: only a2c_updates limits it)
  eval_seed: 10000  # final evaluation on eval_seed .. eval_seed + eval_episodes - 1
  eval_episodes: 20
scenario_seeds: {straight: 2, left: 2, right: 3}  # the paper's seeds (scenario.seed reads these)
