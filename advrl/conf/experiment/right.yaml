# @package _global_
# python -m advrl.run +experiment=right   (the paper's right scenario at its setting)
task: attack
scenario:
  kind: right
