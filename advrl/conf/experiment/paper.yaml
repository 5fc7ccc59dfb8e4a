# @package _global_
# python -m advrl.run +experiment=paper   (the paper's own setting: its PPO at action repeat 1)
# The official code stepped its PPO (trained at repeat 8) one physics frame per action during the
# attack and its evaluation: T = 25 decisions are 25 frames, 0.5 s of simulated time, with the
# patch in view throughout. Here the PPO sees a true stack of its last 4 frames (1 frame apart at
# repeat 1, not 4 copies of the current frame: the official evaluation's bug), and the world model
# is world_model=paper_r1 (g stepping one frame). scenario.kind=left|right for the other windows;
# Table II:  python -m advrl.run -m +experiment=paper scenario.kind=straight,left,right
defaults:
  - override /task: attack   # a group override, so that task=... on the command line still wins
  - override /policy: paper_ppo
  - override /world_model: paper_r1

env:
  action_repeat: 1
attack:
  mode: closed_loop # the simulator in the loop (Alg. 1)
  objective: state  # the target path through g: paper_r1 has no MD-RNN for the frame objective
  T: 25             # decisions = frames at repeat 1: 0.5 s
  eps: 0.9
  iterations: 1000
policy:
  # scenario.seed's default per kind: the first seeds whose track has a window of the kind for the
  # PPO at repeat 1, T 25 (the finder's; at repeat 8 its defaults are others)
  scenario_seeds: {straight: 0, left: 0, right: 0}
scenario:
  kind: straight
  min_start: 60     # decisions (1.2 s): after the camera's zoom-in, as min_start 30 at repeat 2
  max_decisions: 900
