# Run and sweep directories under outputs/ (git-ignored); one directory per job.
run:
  dir: outputs/runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${task}
sweep:
  dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}_${task}
  # numbered job directories: what the sweep readers (advrl/eval/sweep.py) take; TensorBoard names
  # each job's run by its swept overrides inside it (<job>/tb/attack.eps=0.3, advrl/utils/tensorboard.py)
  subdir: ${hydra.job.num}
job:
  chdir: false
# .hydra/ (config.yaml, hydra.yaml, overrides.yaml) is written by advrl.run once the run holds its
# directory's lock, not by Hydra before it: a second run in the same directory must not overwrite it.
output_subdir: null
