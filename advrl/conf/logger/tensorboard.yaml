tensorboard: true
subdir: tb    # events under <run dir>/tb; a sweep's job: <job dir>/tb/<the values the sweep varies>
