# SLURM through hydra-submitit-launcher (its `submitit_slurm`; in the dev and slurm extras):
#   python -m advrl.run -m +experiment=benchmark hydra/launcher=slurm hydra.launcher.partition=<partition>
# One sbatch job array per sweep, one array task per Hydra job; submitit's logs and pickles go to
# <sweep dir>/.submitit/<job id>. Outputs land in the sweep directory as with the local launcher,
# so the sweep directory must be on a file system the compute nodes share.
# Every key of hydra_submitit_launcher.config.SlurmQueueConf can be overridden the same way
# (qos, account, constraint, exclude, gres, additional_parameters, ...).
defaults:
  - submitit_slurm

partition: null       # the SLURM partition (null: the cluster's default partition)
timeout_min: 240      # wall-clock limit per job; an attack is resumable (attack.resume) but
                      # max_num_timeout is 0, so a job past the limit is not resubmitted
cpus_per_task: 2      # the env and the policy/world model (torch_threads=1) run in one process
gpus_per_node: null   # null: no GPU requested (the attack runs on the CPU by default); 1: a GPU, used by device=auto
mem_gb: 8             # per job: the world model, the policy and one simulator are well below this
tasks_per_node: 1
nodes: 1
array_parallelism: 64 # jobs of the array running at once
setup:                # run in the sbatch script before the job (headless pygame)
  - export SDL_VIDEODRIVER=dummy
  - export SDL_AUDIODRIVER=dummy
