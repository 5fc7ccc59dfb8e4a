# @package _global_
# python -m advrl.run +experiment=straight   (the paper's straight scenario at its setting)
defaults:
  - override /scenario: straight

task: attack
