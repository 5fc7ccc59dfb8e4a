# Run and sweep directories under outputs/ (git-ignored); one directory per job.
run:
  dir: outputs/runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${task}
sweep:
  dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}_${task}
  subdir: ${hydra.job.num}
job:
  chdir: false
