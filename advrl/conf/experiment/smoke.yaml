# @package _global_
# python -m advrl.run +experiment=smoke   (a tiny attack, to try a config: seconds, not minutes)
# Two iterations on a short window, one random patch, no margin check and no held-out conditions;
# its numbers say nothing about the attack. Any key can still be set after it, e.g.
#   python -m advrl.run +experiment=smoke scenario.kind=left policy=paper_ppo
defaults:
  - override /task: attack   # a group override, so that task=... on the command line still wins
attack:
  T: 10
  iterations: 2
  select_every: 2
eval:
  random_patches: 1
  margin: false
  robust:
    conditions: 0
