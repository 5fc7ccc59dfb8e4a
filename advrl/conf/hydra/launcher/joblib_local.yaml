# The default launcher (conf/config.yaml): hydra-joblib-launcher's processes on this machine,
# n_jobs at a time. Kept out of conf/hydra/default.yaml so that other launchers
# (hydra/launcher=slurm | ray | submitit_local | basic) compose without joblib's keys.
defaults:
  - joblib

n_jobs: 2   # jobs at a time; 2 suits a shared 2-core machine (each job uses torch_threads=1)
