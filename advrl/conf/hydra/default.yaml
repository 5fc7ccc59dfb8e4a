# Run and sweep directories under outputs/ (git-ignored); one directory per job.
run:
  dir: outputs/runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${task}
sweep:
  dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}_${task}
  subdir: ${hydra.job.num}
job:
  chdir: false
# .hydra/ (config.yaml, hydra.yaml, overrides.yaml) is written by advrl.run once the run holds its
# directory's lock, not by Hydra before it: a second run in the same directory must not overwrite it.
output_subdir: null
