# @package _global_
# The benchmark: the attack on every scenario kind over 12 seeds (3 x 12 jobs), aggregated by
# experiments/benchmark.py (success rate with a 95% Wilson interval, target distance, actions error):
#   python -m advrl.run -m +experiment=benchmark
#   python experiments/benchmark.py outputs/multirun/<date>/<time>_benchmark
# The attack is the ensemble (docs/results.md#the-ensemble-on-the-benchmark): the gradient-free
# search for 48 rollouts, then Alg. 1 for 200 iterations from its patch, then the unrolled model
# (attack.mode=imagination's gradient through all T decisions) for 100 from the best judged patch,
# stopping at the first judged success. Alg. 1 alone on the same windows:
#   python -m advrl.run -m +experiment=benchmark attack.mode=closed_loop attack.queries=null attack.stop.after_success=null
# Command-line overrides come after these params and replace them, e.g. fewer seeds or a cluster:
#   python -m advrl.run -m +experiment=benchmark scenario.seed=100,101 attack.iterations=100
#   python -m advrl.run -m +experiment=benchmark hydra/launcher=slurm hydra.launcher.partition=<p>
# A seed whose track has no feasible scenario of a kind (measured for our agent: right 102 and 106;
# on another CPU right 102 alone, as the finder's rollouts run on the CPU; for the paper's PPO
# more) fails with a one-line ConfigError and leaves no_scenario.json:
# the aggregate leaves it out of that kind's n and names it (our agent: at least 10 per kind). Any
# other failed or missing job is named and refused (aggregated only with --allow-missing). More
# seeds later: run them into another sweep directory and pass both to experiments/benchmark.py; so
# are other attack seeds (seed=1 ...: each its own rows and a table over the seeds).
defaults:
  - override /task: attack   # a group override, so that task=... on the command line still wins

attack:
  mode: ensemble
  ensemble: [search, closed_loop, imagination]  # each from the best judged patch so far (orders measured)
  iterations: 200
  ensemble_iterations:
    imagination: 100   # so that a window no member wins costs at most 2x Alg. 1's 200 iterations
  queries: 48
  stop:
    after_success: 1

hydra:
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}_benchmark
  sweeper:
    params:
      scenario.kind: straight,left,right
      scenario.seed: range(100,112)
