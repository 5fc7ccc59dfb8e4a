# @package _global_
# task=eval_world_model: the world model's figures on fresh rollouts (advrl/tasks/eval_world_model.py).
task: eval_world_model
