# @package _global_
# task=train_world_model: the VAE, the MD-RNN and the car dynamics g (advrl/tasks/train_world_model.py).
task: train_world_model
