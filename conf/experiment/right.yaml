# @package _global_
# python -m advrl.run +experiment=right   (the paper's right scenario at its setting)
defaults:
  - override /scenario: right

task: attack
