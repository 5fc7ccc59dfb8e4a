# `python -m advrl.run --help` (and a bare `python -m advrl.run`): the tasks and the main
# commands; the full composed config is `--cfg job`, Hydra's own flags `--hydra-help`.
app_name: advrl
header: |
  advrl: targeted physical adversarial attacks on deep-RL driving agents (CarRacing).
  One entry, one task per run: python -m advrl.run task=<task> [key=value ...]
  (the console script `advrl` is the same entry: advrl task=<task> [key=value ...])
footer: |
  Every key of the config can be set as key=value (validated: a bad value is refused by name).
  Print the composed config: python -m advrl.run [overrides] --cfg job
  Hydra's own flags (multirun, tab completion, ...): python -m advrl.run --hydra-help
template: |
  ${hydra.help.header}
  Tasks (task=...):
    attack             optimise a patch on the ground and judge it in the world (the main job;
                       set by +experiment=straight|left|right|benchmark)
    robustness         an attack run's patch with Phi moved over a grid (the paper's Fig. 4)
    eval_policy        deterministic episodes of a policy on eval.seeds
    train_policy       train the A2C policy (expert -> behaviour cloning + DAgger -> A2C)
    collect            world-model rollouts into world_model.data_dir
    train_world_model  the VAE, the MD-RNN and the car dynamics g
    eval_world_model   the world model's figures on fresh rollouts
    rollout            drive episodes and report the env's speed (the default task)

  Main commands:
    python -m advrl.run +experiment=straight                      the paper's setting, straight window
    python -m advrl.run +experiment=right policy=paper_ppo        the paper's own PPO (at its repeat 8)
    python -m advrl.run +experiment=paper                         the paper's own setting: its PPO at repeat 1, T 25 (0.5 s)
    python -m advrl.run -m +experiment=straight,left,right        Table II as a sweep
    python -m advrl.run -m +experiment=benchmark                  success rates over seeds
    python -m advrl.run +experiment=left scenario.seed=100        another track for the same kind
    python -m advrl.run +experiment=smoke                         a tiny attack, to try a config (seconds)
    python -m advrl.run +experiment=straight policy=custom policy._target_=my_pkg.MyPolicy
                                                                  your own policy (advrl/policy/custom.py)

  Config groups (group=option):
  $APP_CONFIG_GROUPS
  ${hydra.help.footer}
