# advrl: one config, one group per concern. `python -m advrl.run --cfg job` prints it resolved.
# Experiments are `+experiment=<name>` overrides (conf/experiment/*.yaml, `# @package _global_`).
defaults:
  - config_schema          # the typed schema (advrl/config/schema.py): types and keys checked
  - _self_
  - task: rollout          # what to do (advrl/tasks/): a group of one-key configs, so task=<TAB> completes the tasks
  - env: carracing
  - policy: a2c
  - world_model: default
  - rollout: default
  - eval: default
  - scenario: default
  - attack: default
  - robustness: default
  - trainer: default
  - logger: tensorboard
  - hydra: default
  - override hydra/launcher: joblib_local   # multirun jobs in parallel on the local cores (2 at a time)
  - override hydra/help: advrl              # --help: the tasks and the main commands
  - override hydra/job_logging: advrl       # run.log written through no link (advrl/io/run_dir.py)

seed: 0              # seeds python, numpy, torch and the env's episodes
device: auto         # auto (CUDA when present, else CPU) | cpu | cuda
torch_threads: 1     # torch intra-op threads per job, >= 1 (1 is fastest on a shared 2-core CPU)
skip_finished: true  # a job whose run directory holds its verified result (same config) is not redone (advrl/run.py)
