# CarRacing (gymnasium physics) as the agent sees it. One action repeat everywhere: policy
# training, world-model data, attack and evaluation. T counts decisions:
# T decisions = T * action_repeat / 50 simulated seconds (T=25 -> 1.0 s at repeat 2).
id: advrl/CarRacing-v0
renderer: fast          # fast | gymnasium (gymnasium's own pygame path)
action_repeat: 2
frame_stack: 4
max_episode_steps: 1000 # physics frames, as CarRacing-v3
