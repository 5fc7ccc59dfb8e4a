# @package _global_
# task=eval_policy: deterministic episodes of a policy on eval.seeds (advrl/tasks/eval_policy.py).
task: eval_policy
