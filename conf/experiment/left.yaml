# @package _global_
# python -m advrl.run +experiment=left   (the paper's left scenario at its setting)
defaults:
  - override /scenario: left

task: attack
