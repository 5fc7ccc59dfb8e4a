# @package _global_
# python -m advrl.run +experiment=left   (the paper's left scenario at its setting)
task: attack
scenario:
  kind: left
