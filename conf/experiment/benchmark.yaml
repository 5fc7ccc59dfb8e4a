# @package _global_
# The benchmark: the attack on every scenario kind over 10 seeds (3 x 10 jobs), aggregated by
# experiments/benchmark.py (success rate with a 95% Wilson interval, target distance, actions error):
#   python -m advrl.run -m +experiment=benchmark
#   python experiments/benchmark.py outputs/multirun/<date>/<time>_benchmark
# Command-line overrides come after these params and replace them, e.g. fewer seeds or a cluster:
#   python -m advrl.run -m +experiment=benchmark scenario.seed=100,101 attack.iterations=200
#   python -m advrl.run -m +experiment=benchmark hydra/launcher=slurm hydra.launcher.partition=<p>
# A seed whose track has no feasible scenario of a kind fails with a one-line ConfigError; the
# aggregate names such jobs (and aggregates the rest only with --allow-missing).
task: attack

hydra:
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}_benchmark
  sweeper:
    params:
      scenario: straight,left,right
      scenario.seed: range(100,110)
