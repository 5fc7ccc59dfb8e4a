# @package _global_
# python -m advrl.run +experiment=straight   (the paper's straight scenario at its setting)
task: attack
scenario:
  kind: straight
