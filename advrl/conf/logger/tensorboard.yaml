tensorboard: true
subdir: tb    # events under <run dir>/tb
