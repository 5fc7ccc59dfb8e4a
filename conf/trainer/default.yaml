# lightning.Trainer keyword arguments (extra ones: +trainer.<key>=<value>)
max_epochs: 10
accelerator: auto
devices: 1
log_every_n_steps: 10
gradient_clip_val: null
enable_progress_bar: true
deterministic: true
