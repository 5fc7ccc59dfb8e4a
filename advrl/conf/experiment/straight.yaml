# @package _global_
# python -m advrl.run +experiment=straight   (the paper's straight scenario at its setting)
defaults:
  - override /task: attack   # a group override, so that task=... on the command line still wins
scenario:
  kind: straight
