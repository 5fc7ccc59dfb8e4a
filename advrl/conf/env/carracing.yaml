# CarRacing (gymnasium physics) as the agent sees it. One action repeat everywhere: policy
# training, world-model data, attack and evaluation: the policy's trained one by default. T counts
# decisions: T decisions = T * action_repeat / 50 simulated seconds (T=25: 1.0 s at repeat 2, 4.0 s at 8);
# the times set in seconds (attack.horizon_s, attack.eot.start_*_s, scenario.view_seconds) are converted with it.
id: advrl/CarRacing-v0  # the only env advrl builds (any other id is refused)
renderer: fast          # fast | gymnasium (gymnasium's own pygame path)
action_repeat: ${policy.action_repeat}  # the policy's own (conf/policy: a2c 2, paper_ppo 8); set it to override (warned)
frame_stack: 4
max_episode_steps: 1000 # physics frames, as CarRacing-v3
