# @package hydra
# Ray through hydra-ray-launcher (its local `ray` launcher), the optional `ray` extra:
# pip install -e '.[ray]'. Then
#   python -m advrl.run -m +experiment=benchmark hydra/launcher=ray_local                                  # a Ray started here
#   python -m advrl.run -m +experiment=benchmark hydra/launcher=ray_local hydra.launcher.ray.init.address=auto   # a running cluster
# Written out in full (not `defaults: [ray]`) so that it composes, and `--cfg hydra` shows it,
# without the plugin; named ray_local, not ray, so that Hydra does not match it against the
# plugin's `ray` schema (a deprecation warning at every launch). The package is `hydra`, not
# `hydra.launcher`, for the callback below: it checks that the plugin is installed and that the
# cluster's address answers, and starts or joins Ray itself (advrl/utils/ray_launcher.py), so that
# a failure is one line naming the address.
# Jobs write into the sweep directory, so on a multi-node cluster it must be on a shared file system.
launcher:
  _target_: hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher
  ray:
    init:                       # keyword arguments of ray.init()
      address: null             # null: a Ray on this machine; auto, <head>:6379 or ray://<head>:10001: a running cluster
      object_store_memory: null # Ray's default; a size makes ray.init refuse to join a cluster
    remote:                     # keyword arguments of ray.remote() for each job
      num_cpus: 1               # a job is one process at torch_threads=1: 2 jobs at a time on 2 cores
      num_gpus: 0               # the attack runs on the CPU by default
      max_calls: 1              # a fresh worker process per job (torch/pygame state is not shared between jobs)
      runtime_env:
        env_vars:               # headless pygame on the workers, whatever the shell that started Ray had
          SDL_VIDEODRIVER: dummy
          SDL_AUDIODRIVER: dummy
callbacks:
  ray_start:
    _target_: advrl.utils.ray_launcher.StartRay
