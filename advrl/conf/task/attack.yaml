# @package _global_
# task=attack: optimise a patch on the ground and judge it in the world (advrl/tasks/attack.py); +experiment=... sets it.
task: attack
