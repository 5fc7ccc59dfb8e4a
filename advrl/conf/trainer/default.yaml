# The lightning.Trainer keywords shared by every training: the world model's stages (VAE, MD-RNN,
# g; task=train_world_model) and the policy's (BC rounds, A2C; task=train_policy). Epochs, time
# budgets and the device are per stage: world_model.{vae,mdrnn,dynamics}.max_epochs and
# world_model.device, policy.train.*. null leaves the stage's own value (see TrainerConfig
# in advrl/config/schema.py). Only these keys exist: others are rejected.
log_every_n_steps: null     # stage defaults: 10 (A2C: 1)
gradient_clip_val: null     # stage defaults: 1.0 for MD-RNN and g, none for VAE and BC; 0 = off.
                            # A2C clips in its own step (policy.train.a2c_max_grad_norm): a value
                            # here is left out of A2C's Trainer, with a warning
enable_progress_bar: true   # Lightning's progress bar
deterministic: true         # torch.use_deterministic_algorithms(True) (docs/determinism.md)
