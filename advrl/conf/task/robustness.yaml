# @package _global_
# task=robustness: an attack run's patch with Phi moved over a grid (advrl/tasks/robustness.py).
task: robustness
