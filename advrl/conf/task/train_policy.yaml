# @package _global_
# task=train_policy: train the A2C policy (advrl/tasks/train_policy.py).
task: train_policy
