# @package _global_
# task=collect: world-model rollouts into world_model.data_dir (advrl/tasks/collect.py).
task: collect
