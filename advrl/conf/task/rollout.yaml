# @package _global_
# task=rollout: drive episodes and report the env's speed, the default task (advrl/tasks/rollout.py).
task: rollout
