# @package _global_
# python -m advrl.run +experiment=left   (the paper's left scenario at its setting)
defaults:
  - override /task: attack   # a group override, so that task=... on the command line still wins
scenario:
  kind: left
