# Ray through hydra-ray-launcher (its local `ray` launcher); an optional extra, not installed by
# default: `pip install -e .[ray]` (hydra-ray-launcher pulls ray). Then
#   python -m advrl.run -m +experiment=benchmark hydra/launcher=ray                          # Ray on this machine
#   python -m advrl.run -m +experiment=benchmark hydra/launcher=ray hydra.launcher.ray.init.address=auto  # a running cluster
# Written out in full (the plugin's RayLauncherConf: _target_ + ray.init + ray.remote) so that it
# composes, and `--cfg hydra` shows it, without the plugin; launching needs the plugin.
# Jobs write into the sweep directory, so on a multi-node cluster it must be on a shared file system.
_target_: hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher
ray:
  init:               # keyword arguments of ray.init()
    address: null     # null: start a local Ray; "auto" or ray://<head>:10001: join a running cluster
  remote:             # keyword arguments of ray.remote() for each job
    num_cpus: 2       # as the SLURM launcher's cpus_per_task: env + torch_threads=1
    num_gpus: 0       # the attack runs on the CPU by default
    max_calls: 1      # a fresh worker process per job (torch/pygame state is not shared between jobs)
